"""The fixed op table of protocol v1: which service serves each op, whether a client may resend it after a
timeout (Lazy Pirate), and the client's default deadline. PROTOCOL.md restates this table.

Every op is idempotent on the wire because a server remembers its last 256 replies by request id and answers a
repeated id from that memory; `idempotent` here says more: running the same args twice under fresh ids gives
the same result and no extra side effect, so a client may also retry it after a server restart.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class OpInfo:
    service: str
    idempotent: bool
    timeout_s: float
    long: bool = False


OPS: dict[str, OpInfo] = {
    # both services
    "ping": OpInfo("*", True, 1.0),
    "info": OpInfo("*", True, 1.0),
    "echo": OpInfo("*", True, 5.0),
    # scene_server
    "load_mesh": OpInfo("scene_server", True, 30.0, long=True),
    "render": OpInfo("scene_server", True, 10.0),
    "raycast": OpInfo("scene_server", True, 10.0),
    "project": OpInfo("scene_server", True, 5.0),
    "seed": OpInfo("scene_server", True, 300.0, long=True),
    "solve_pnp": OpInfo("scene_server", True, 5.0),
    "score": OpInfo("scene_server", True, 60.0, long=True),  # IoU/VSD cost up to 0.4 s per estimate
    "render_pool": OpInfo("scene_server", True, 600.0, long=True),  # a shard of 64 views: about 1 s
    "feed": OpInfo("scene_server", True, 5.0),
    # nn_server
    "train_frame": OpInfo("nn_server", True, 5.0),
    "train_status": OpInfo("nn_server", True, 2.0),
    "predict": OpInfo("nn_server", True, 10.0, long=True),
    "save": OpInfo("nn_server", True, 60.0, long=True),
    "load": OpInfo("nn_server", True, 60.0, long=True),
    "train_start": OpInfo("nn_server", True, 60.0, long=True),  # reads a pool, decodes background photos
    "train_stop": OpInfo("nn_server", True, 10.0),
    # not idempotent: every call hands out new indices (a lost reply's lease expires and its indices return)
    "lease": OpInfo("nn_server", False, 5.0),
}


def op_timeout(op: str) -> float:
    info = OPS.get(op)
    return info.timeout_s if info else 10.0


def op_idempotent(op: str) -> bool:
    info = OPS.get(op)
    return bool(info and info.idempotent)
