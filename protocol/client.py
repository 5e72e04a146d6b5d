"""A keyloc client: REQ socket, per-op deadlines, and the ZeroMQ guide's Lazy Pirate retries.

On a timeout the REQ socket is stuck in its send/receive lockstep, so the client closes it, opens a fresh one and
resends the same request (same id, so the server answers from its reply memory if the first copy did run). Only
ops marked idempotent in protocol.ops are resent; after `retries` attempts the client raises ServiceTimeout.
"""

from __future__ import annotations

import itertools
import os
import time
import uuid
from typing import Any

import numpy as np
import zmq

from . import envelope as E
from .errors import OpError, RemoteError, ServiceTimeout
from .ops import op_idempotent, op_timeout

__all__ = ["Client", "RemoteError", "ServiceTimeout"]


class Client:
    """One connection to one service. Not thread-safe: use one Client per thread."""

    def __init__(
        self,
        endpoint: str,
        *,
        retries: int = 3,
        timeout_s: float | None = None,
        context: zmq.Context | None = None,
        name: str = "keyloc-client",
    ) -> None:
        self.endpoint = endpoint
        self.retries = max(1, retries)
        self.timeout_s = timeout_s  # overrides every op's default when set
        self._ctx = context or zmq.Context.instance()
        self._sock: zmq.Socket | None = None
        self._prefix = f"{name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._counter = itertools.count()

    # ------------------------------------------------------------------ socket lifecycle

    def _open(self) -> zmq.Socket:
        if self._sock is None:
            s = self._ctx.socket(zmq.REQ)
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.MAXMSGSIZE, E.ZMQ_MAXMSGSIZE)
            s.connect(self.endpoint)
            self._sock = s
        return self._sock

    def _reset(self) -> None:
        if self._sock is not None:
            self._sock.close(0)
            self._sock = None

    def close(self) -> None:
        self._reset()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def new_id(self) -> str:
        return f"{self._prefix}-{next(self._counter)}"

    # ------------------------------------------------------------------ calls

    def call(
        self,
        op: str,
        args: dict | None = None,
        buffers: dict[str, Any] | None = None,
        *,
        wait_busy_s: float = 0.0,
        **options: Any,
    ) -> tuple[dict, dict[str, np.ndarray]]:
        """Send one request and return (result, buffers); raise RemoteError for `ok: false`.

        options: request's (timeout_s, retries, id). `wait_busy_s`: when the service answers `busy`, wait its
        `retry_after_ms` and try again (with a new id), for up to this many seconds in total.
        """
        give_up_at = time.monotonic() + wait_busy_s
        while True:
            reply = self.request(op, args, buffers, **options)
            if reply.ok:
                return reply.result, reply.buffers
            err = reply.error
            if err.get("code") == "busy" and time.monotonic() < give_up_at:
                time.sleep(min(max(err.get("retry_after_ms", 100), 10) * 1e-3, give_up_at - time.monotonic()))
                options["id"] = None
                continue
            raise RemoteError(op, err)

    def request(
        self,
        op: str,
        args: dict | None = None,
        buffers: dict[str, Any] | None = None,
        *,
        timeout_s: float | None = None,
        retries: int | None = None,
        id: str | None = None,
    ) -> E.Message:
        """Send one request and return the decoded reply message, ok or not (Lazy Pirate on timeouts)."""
        rid = id or self.new_id()
        frames = E.encode_request(op, rid, args, buffers)
        timeout = timeout_s if timeout_s is not None else (self.timeout_s or op_timeout(op))
        attempts = (retries if retries is not None else self.retries) if op_idempotent(op) else 1
        for _ in range(attempts):
            sock = self._open()
            sock.send_multipart(frames, copy=False)
            deadline = time.monotonic() + timeout
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                # a receive timeout rather than poll(): one call fewer per round trip on the hot path
                sock.setsockopt(zmq.RCVTIMEO, int(left * 1e3) + 1)
                try:
                    reply_frames = sock.recv_multipart(copy=False)
                except zmq.Again:
                    break
                try:
                    msg = E.decode_reply(reply_frames)
                except OpError as e:
                    self._reset()
                    raise RemoteError(
                        op, {"code": "internal", "message": f"malformed reply: {e.message}"}
                    ) from e
                if msg.header.get("id") == rid:
                    return msg
                # a reply to something else cannot arrive on a fresh REQ socket; ignore defensively
            self._reset()  # the REQ socket is wedged in lockstep: close it, reopen, resend (Lazy Pirate)
        tried = f"{attempts} attempt{'s' if attempts > 1 else ''}"
        raise ServiceTimeout(
            f"{op}: no reply from {self.endpoint} within {timeout:.1f} s ({tried}); is the service running?"
        )

    def ping(self, timeout_s: float = 1.0) -> dict:
        return self.call("ping", timeout_s=timeout_s)[0]

    def wait_ready(self, timeout_s: float = 30.0) -> dict:
        """Ping until the service answers or `timeout_s` passes."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.call("ping", timeout_s=0.5, retries=1)[0]
            except ServiceTimeout:
                if time.monotonic() > deadline:
                    raise
