"""A keyloc service: an op table served over one ZeroMQ ROUTER socket.

Clients are REQ sockets (lockstep: one request, one reply). The server side is a ROUTER so that it can keep
answering `ping` and `info` while a long op (predict, load_mesh, seed, ...) runs on a worker thread: the ZeroMQ
guide's asynchronous-server pattern. The worker hands its finished reply back to the socket thread over an inproc
PUSH/PULL pair, because a ZeroMQ socket must only be used by one thread.

- A malformed request gets an error reply; nothing in it can stop the loop.
- The last 256 replies are remembered by request id together with a digest of the request's header frame; a
  repeated id with the same digest (a Lazy Pirate resend: the same frames on a new socket) is answered from that
  memory without running the op again, also when the first copy is still running. A repeated id with another
  digest (another client, or other args) is refused with bad_request (field "id"): it must not get a reply that
  was computed for someone else's request.
- A second long op while one runs gets `busy` with `retry_after_ms`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import signal
import sys
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zmq

from . import envelope as E
from .envelope import Image, Message
from .errors import OpError
from .ops import OPS

__all__ = ["Service", "Image", "Handler", "run_main"]

log = logging.getLogger("keyloc.service")

Handler = Callable[[dict, dict[str, np.ndarray]], tuple[dict, dict[str, Any]]]
REPLY_MEMORY = 256
# The memory also has a byte budget: 256 replies that carry images would pin hundreds of MiB. A reply bigger than
# a quarter of it is not remembered (a resend of it runs the op again, which idempotent ops allow).
REPLY_MEMORY_BYTES = 64 * 1024 * 1024


def request_digest(header_frame: Any) -> bytes:
    """The reply memory's key beside the id: a 128-bit BLAKE2b of the request's header frame (its op, args and
    buffer descriptors; the buffer bytes are not read). A resend carries the same frames, so the same digest.
    BLAKE2b runs at about 1 GB/s, a few microseconds for a typical header."""
    return hashlib.blake2b(E._frame_view(header_frame), digest_size=16).digest()


@dataclass
class _Op:
    name: str
    handler: Handler
    idempotent: bool
    long: bool


class Service:
    """An op table plus the socket loop that serves it."""

    def __init__(self, name: str, version: str, info_extra: Callable[[], dict] | None = None) -> None:
        self.name = name
        self.version = version
        self.started = time.monotonic()
        self._parent = os.getppid()  # read before READY is printed: the parent may die right after it
        self.ops: dict[str, _Op] = {}
        self.info_extra = info_extra
        self._stop = threading.Event()
        self._replies: OrderedDict[str, tuple[bytes, list, int]] = (
            OrderedDict()
        )  # id -> (digest, reply, bytes)
        self._replies_bytes = 0
        # id -> (digest, routing envelopes waiting for the long op's reply)
        self._inflight: dict[str, tuple[bytes, list[list[bytes]]]] = {}
        self._long_running: str | None = None
        self._long_started = 0.0
        self._work: list = []
        self._work_cv = threading.Condition()
        self._ctx: zmq.Context | None = None
        self._done_addr = f"inproc://keyloc-done-{uuid.uuid4().hex}"
        self.endpoint: str | None = None
        self.stats = {"requests": 0, "errors": 0, "resent": 0}
        self.register("ping", self._ping, idempotent=True)
        self.register("info", self._info, idempotent=True)
        self.register("echo", self._echo, idempotent=True)

    # -------------------------------------------------------------------------------- op table

    def register(self, name: str, handler: Handler, *, idempotent: bool, long: bool | None = None) -> None:
        """Add an op. Its flags must agree with protocol.ops.OPS, the table PROTOCOL.md restates."""
        known = OPS.get(name)
        if known is None:
            raise ValueError(f"op {name!r} is not in protocol.ops.OPS; the op list is fixed")
        if known.service not in ("*", self.name):
            raise ValueError(f"op {name!r} belongs to {known.service}, not {self.name}")
        long = known.long if long is None else long
        if (idempotent, long) != (known.idempotent, known.long):
            raise ValueError(
                f"op {name!r}: idempotent={idempotent}, long={long} disagree with protocol.ops.OPS"
                f" (idempotent={known.idempotent}, long={known.long})"
            )
        self.ops[name] = _Op(name, handler, idempotent, long)

    def _ping(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        return {"pong": True, "service": self.name, "time": time.time()}, {}

    def _info(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        result = {
            "service": self.name,
            "version": self.version,
            "protocol_versions": list(E.SUPPORTED_VERSIONS),
            "ops": [{"name": o.name, "idempotent": o.idempotent, "long": o.long} for o in self.ops.values()],
            "uptime_s": time.monotonic() - self.started,
            "pid": os.getpid(),
            "busy": self._long_running,
            "limits": {
                "max_frames": E.MAX_FRAMES,
                "max_header_bytes": E.MAX_HEADER_BYTES,
                "max_buffer_bytes": E.MAX_BUFFER_BYTES,
                "max_total_bytes": E.MAX_TOTAL_BYTES,
                "max_elements": E.MAX_ELEMENTS,
                "zmq_maxmsgsize": E.ZMQ_MAXMSGSIZE,
            },
        }
        if self.info_extra is not None:
            result.update(self.info_extra())
        return result, {}

    # echo is served by _dispatch from the raw frames, so that buffers come back byte for byte
    def _echo(self, args: dict, buffers: dict) -> tuple[dict, dict]:  # pragma: no cover - see _dispatch
        raise AssertionError("echo is handled in _dispatch")

    # -------------------------------------------------------------------------------- handling

    def _run_handler(self, op: _Op, msg: Message) -> list:
        """Run one op to a list of reply frames. Never raises."""
        try:
            if op.name == "echo":
                hashes = (
                    msg.args.get("hash", True) is not False
                )  # "hash": false skips it (bench/transport.py)
                digests = {d["name"]: E.sha256_hex(E._frame_view(f)) for d, f in msg.raw} if hashes else {}
                result = {"sha256": digests, "args": msg.args}
                bufs = {d["name"]: (d, data) for d, data in msg.raw}
                return E.encode_reply(op.name, msg.id, result, bufs)
            result, bufs = op.handler(msg.args, msg.buffers)
            return E.encode_reply(op.name, msg.id, result, bufs)
        except OpError as e:
            self.stats["errors"] += 1
            return E.encode_error(op.name, msg.id, e)
        except Exception as e:  # a bug in a handler must not take the service down
            self.stats["errors"] += 1
            log.error("op %s failed:\n%s", op.name, traceback.format_exc())
            return E.encode_error(op.name, msg.id, OpError("internal", f"{type(e).__name__}: {e}"))

    def _decode(self, frames: list) -> tuple[Message | None, list | None]:
        """(message, None), or (None, error reply) for a message that does not decode. Never raises."""
        try:
            return E.decode_request(frames), None
        except OpError as e:
            error = e
        except Exception as e:  # a bug in decode must not stop the service: answer `internal`, keep serving
            log.error("decode failed:\n%s", traceback.format_exc())
            error = OpError("internal", f"decode failed: {type(e).__name__}: {str(e)[:200]}")
        self.stats["errors"] += 1
        header_op, header_id = None, None
        try:
            header_op, header_id = E.recover_op_id(E.parse_header(E._frame_view(frames[0])))
        except Exception:  # the header itself is unreadable: op and id are null in the reply
            pass
        return None, E.encode_error(header_op, header_id, error)

    def handle(self, frames: list) -> tuple[Message | None, list | None]:
        """Decode, and run a short op at once: (message, reply frames). For a long op the reply is None and the
        caller queues it. A message that does not decode gives (None, error reply)."""
        msg, error = self._decode(frames)
        if msg is None:
            return None, error
        return msg, self._dispatch(msg)

    def _dispatch(self, msg: Message) -> list | None:
        op = self.ops.get(msg.op)
        if op is None:
            self.stats["errors"] += 1
            err = OpError("unknown_op", f"{self.name} has no op {msg.op!r}; see `info` for its ops", "op")
            return E.encode_error(msg.op, msg.id, err)
        if op.long:
            return None
        return self._run_handler(op, msg)

    # -------------------------------------------------------------------------------- socket loop

    def bind(self, endpoint: str) -> str:
        """Bind the ROUTER socket (port 0 picks a free one) and return the endpoint actually bound."""
        self._ctx = zmq.Context.instance()
        sock = self._ctx.socket(zmq.ROUTER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, E.ZMQ_MAXMSGSIZE)
        host, _, port = endpoint.rpartition(":")
        if endpoint.startswith("tcp://") and port == "0":
            sock.bind(f"{host}:*")
        else:
            sock.bind(endpoint)
        self._sock = sock
        self.endpoint = sock.getsockopt(zmq.LAST_ENDPOINT).decode()
        self._done = self._ctx.socket(zmq.PULL)
        self._done.bind(self._done_addr)
        return self.endpoint

    def stop(self) -> None:
        self._stop.set()
        with self._work_cv:
            self._work_cv.notify_all()

    def _remember(self, id_: str, digest: bytes, reply: list) -> None:
        size = E.frames_nbytes(reply)
        if size > REPLY_MEMORY_BYTES // 4:
            return
        old = self._replies.pop(id_, None)
        if old is not None:
            self._replies_bytes -= old[2]
        self._replies[id_] = (digest, reply, size)
        self._replies_bytes += size
        while len(self._replies) > REPLY_MEMORY or self._replies_bytes > REPLY_MEMORY_BYTES:
            _, (_, _, dropped) = self._replies.popitem(last=False)
            self._replies_bytes -= dropped

    def _id_reused(self, msg: Message) -> list:
        self.stats["errors"] += 1
        err = OpError(
            "bad_request",
            f"id {msg.id!r} was already used for a different request (another op, args or buffers); "
            "a resend must repeat the same frames, a new request needs a new id",
            "id",
        )
        return E.encode_error(msg.op, msg.id, err)

    def _send(self, envelope: list, reply: list) -> None:
        try:
            self._sock.send_multipart([*envelope, *reply], copy=False)
        except zmq.ZMQError as e:  # the peer went away; ROUTER drops, but be safe
            log.warning("reply not sent: %s", e)

    def _worker(self) -> None:
        push = self._ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.connect(self._done_addr)
        try:
            while not self._stop.is_set():
                with self._work_cv:
                    while not self._work and not self._stop.is_set():
                        self._work_cv.wait(0.5)
                    if self._stop.is_set():
                        return
                    op, msg = self._work.pop(0)
                reply = self._run_handler(op, msg)
                push.send_multipart([msg.id.encode(), *reply], copy=False)
        finally:
            push.close()

    def _split_envelope(self, frames: list) -> tuple[list, list]:
        # REQ peers put an empty delimiter after their routing id; a bare DEALER may not.
        if len(frames) >= 2 and len(frames[1]) == 0:
            return [frames[0].bytes, b""], frames[2:]
        return [frames[0].bytes], frames[1:]

    def serve_forever(self) -> None:
        worker = threading.Thread(target=self._worker, name=f"{self.name}-long-ops", daemon=True)
        worker.start()
        poller = zmq.Poller()
        poller.register(self._sock, zmq.POLLIN)
        poller.register(self._done, zmq.POLLIN)
        # A service started by a command or a test (KEYLOC_EXIT_WITH_PARENT=1) stops when that parent dies, so a
        # killed test run or demo leaves no orphans holding ports and cores.
        parent = self._parent if os.environ.get("KEYLOC_EXIT_WITH_PARENT") == "1" else None
        try:
            while not self._stop.is_set():
                if parent is not None and os.getppid() != parent:
                    log.warning("parent process %d is gone: shutting down", parent)
                    break
                events = dict(poller.poll(100))
                if self._done in events:
                    self._finish_long()
                if self._sock in events:
                    try:
                        self._receive_one()
                    except Exception:  # the last line of defence: log, and keep serving the others
                        log.error("request handling failed:\n%s", traceback.format_exc())
        finally:
            self.stop()
            worker.join(timeout=2)
            self._sock.close(0)
            self._done.close(0)

    def _finish_long(self) -> None:
        frames = self._done.recv_multipart(copy=False)
        id_ = frames[0].bytes.decode()
        reply = frames[1:]
        self._long_running = None
        digest, envelopes = self._inflight.pop(id_)
        self._remember(id_, digest, reply)
        for envelope in envelopes:
            self._send(envelope, reply)

    def _receive_one(self) -> None:
        frames = self._sock.recv_multipart(copy=False)
        self.stats["requests"] += 1
        if len(frames) < 2:
            return  # nothing beyond a routing id: no reply is possible
        envelope, body = self._split_envelope(frames)
        digest = request_digest(body[0]) if body else b""  # (an empty body is refused by decode)
        msg, reply = self.handle_or_remember(body, digest)
        if msg is None or reply is not None:
            if reply is not None:
                self._send(envelope, reply)
            return
        inflight = self._inflight.get(msg.id)
        if inflight is not None:
            if inflight[0] != digest:
                self._send(envelope, self._id_reused(msg))
                return
            # a resend of the long op still running: answer both when it is done
            self.stats["resent"] += 1
            inflight[1].append(envelope)
            return
        reply = self._dispatch(msg)
        if reply is not None:
            if not self._is_busy_reply(reply):
                self._remember(msg.id, digest, reply)
            self._send(envelope, reply)
            return
        # a long op
        if self._long_running is not None:
            elapsed_ms = int((time.monotonic() - self._long_started) * 1e3)
            err = OpError(
                "busy",
                f"{msg.op}: a long op ({self._long_running}) is running; retry later",
                None,
                retry_after_ms=max(50, min(1000, elapsed_ms)),
            )
            self._send(envelope, E.encode_error(msg.op, msg.id, err))
            return
        self._long_running = msg.op
        self._long_started = time.monotonic()
        self._inflight[msg.id] = (digest, [envelope])
        with self._work_cv:
            self._work.append((self.ops[msg.op], msg))
            self._work_cv.notify()

    def handle_or_remember(
        self, body: list, digest: bytes | None = None
    ) -> tuple[Message | None, list | None]:
        """Decode; a repeated id is answered from the reply memory. Returns (msg, reply) where reply is set when
        the answer is already known (an error, a remembered reply, or the refusal of an id reused for another
        request), and None when the op must run. `digest`: request_digest(body[0]), if already computed."""
        msg, error = self._decode(body)
        if msg is None:
            return None, error
        remembered = self._replies.get(msg.id)
        if remembered is not None:
            if remembered[0] != (digest if digest is not None else request_digest(body[0])):
                return msg, self._id_reused(msg)
            self.stats["resent"] += 1
            return msg, remembered[1]
        return msg, None

    @staticmethod
    def _is_busy_reply(reply: list) -> bool:
        head = reply[0].bytes if hasattr(reply[0], "bytes") else bytes(reply[0])
        return b'"ok":false' in head and b'"code":"busy"' in head


def _configure_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )


def run_main(
    name: str,
    default_bind: str,
    build: Callable[[], Service],
    argv: list[str] | None = None,
) -> int:
    """The `python -m <service>` entry point: parse --bind/--log-level, build, bind, print KEYLOC_READY, serve
    until SIGINT/SIGTERM."""
    import argparse

    p = argparse.ArgumentParser(
        prog=f"python -m {name}", description=f"keyloc {name} (protocol v1 over ZeroMQ)"
    )
    p.add_argument(
        "--bind", default=default_bind, help=f"ZeroMQ endpoint (default {default_bind}; port 0 = free)"
    )
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    a = p.parse_args(argv)
    _configure_logging(a.log_level)
    svc = build()
    try:
        endpoint = svc.bind(a.bind)
    except zmq.ZMQError as e:
        print(
            f"{name}: cannot bind {a.bind}: {e} (is another service using the port? try --bind ...:0)",
            file=sys.stderr,
        )
        return 2

    def _on_signal(signum: int, frame: object) -> None:
        log.info("signal %d: shutting down", signum)
        svc.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    ready = {"service": name, "endpoint": endpoint, "pid": os.getpid(), "version": svc.version}
    print("KEYLOC_READY " + json.dumps(ready), flush=True)
    svc.serve_forever()
    log.info("%s stopped", name)
    return 0
