"""Finding or starting the services a command needs.

`--scene`/`--nn` endpoints connect to running services. Where one is omitted, the command starts it on a free
loopback port (`python -m scene_server --bind tcp://127.0.0.1:0`), waits for its KEYLOC_READY line and stops it
at exit. Started services share the machine with the command, so they get one thread each (protocol/threads.py).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

from protocol.client import Client
from protocol.threads import shared_machine_env


@dataclass
class Started:
    module: str
    proc: subprocess.Popen
    endpoint: str

    def stop(self, timeout_s: float = 15.0) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def start(module: str, timeout_s: float = 120.0, threads: int = 1, log_level: str = "WARNING") -> Started:
    """Start `python -m module` on a free loopback port; return once it printed KEYLOC_READY."""
    proc = subprocess.Popen(
        [sys.executable, "-m", module, "--bind", "tcp://127.0.0.1:0", "--log-level", log_level],
        stdout=subprocess.PIPE,
        text=True,
        env=shared_machine_env(threads),
    )
    assert proc.stdout is not None
    found: dict = {}

    def _read() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            if line.startswith("KEYLOC_READY ") and not found:
                found.update(json.loads(line[len("KEYLOC_READY ") :]))
        # keep draining so the child never blocks on a full pipe

    threading.Thread(target=_read, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not found:
        if proc.poll() is not None:
            raise RuntimeError(f"{module} exited with code {proc.returncode} before it was ready")
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"{module} did not start within {timeout_s:.0f} s")
        time.sleep(0.05)
    return Started(module, proc, found["endpoint"])


@contextlib.contextmanager
def services(
    scene: str | None = None, nn: str | None = None, need=("scene", "nn")
) -> Iterator[tuple[str, str]]:
    """Yield (scene_endpoint, nn_endpoint): given ones are checked with ping, missing ones are started."""
    started: list[Started] = []
    endpoints = {"scene": scene, "nn": nn}
    try:
        for role, module in (("scene", "scene_server"), ("nn", "nn_server")):
            if role not in need:
                continue
            if endpoints[role]:
                with Client(endpoints[role]) as c:
                    c.ping(timeout_s=float(os.environ.get("KEYLOC_PING_TIMEOUT", "3")))
                continue
            s = start(module)
            started.append(s)
            endpoints[role] = s.endpoint
        yield endpoints["scene"] or "", endpoints["nn"] or ""
    finally:
        for s in reversed(started):
            s.stop()


def add_service_args(p) -> None:
    """The --scene/--nn flags every service-using command takes."""
    p.add_argument("--scene", default=None, help="scene_server endpoint (default: start one on loopback)")
    p.add_argument("--nn", default=None, help="nn_server endpoint (default: start one on loopback)")
