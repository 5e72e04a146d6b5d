"""The reply memory (PROTOCOL.md section 7) answers a resend of the same request, never another request that
happens to reuse its id: replies are remembered by id plus a digest of the request header."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator

import pytest
import zmq

from protocol import envelope as E
from protocol.service import Service


def _req(endpoint: str) -> zmq.Socket:
    s = zmq.Context.instance().socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoint)
    return s


def _exchange(endpoint: str, frames: list[bytes], timeout_ms: int = 5000) -> dict:
    """Send frames on a fresh REQ socket (as a Lazy Pirate resend does) and return the reply header."""
    s = _req(endpoint)
    try:
        s.send_multipart(frames)
        assert s.poll(timeout_ms), "no reply"
        return json.loads(s.recv_multipart()[0])
    finally:
        s.close(0)


def _frames(op: str, id_: str, args: dict) -> list[bytes]:
    return [bytes(f) for f in E.encode_request(op, id_, args)]


def test_a_resend_of_the_same_frames_on_a_new_socket_gets_the_remembered_reply(scene_service):
    frames = _frames("info", "rm-resend-1", {})
    first = _exchange(scene_service, frames)
    time.sleep(0.05)
    again = _exchange(scene_service, frames)
    assert again == first  # uptime_s unchanged: the op did not run again


def test_an_id_reused_with_other_args_is_refused_naming_the_id(scene_service):
    first = _exchange(scene_service, _frames("echo", "rm-reuse-1", {"client": "a"}))
    assert first["ok"] is True and first["result"]["args"] == {"client": "a"}
    other = _exchange(scene_service, _frames("echo", "rm-reuse-1", {"client": "b"}))
    assert other["ok"] is False
    assert (other["error"]["code"], other["error"]["field"]) == ("bad_request", "id")
    assert other["id"] == "rm-reuse-1"


def test_an_id_reused_with_another_op_is_refused_naming_the_id(nn_service):
    assert _exchange(nn_service, _frames("ping", "rm-reuse-op", {}))["ok"] is True
    other = _exchange(nn_service, _frames("info", "rm-reuse-op", {}))
    assert (other["ok"], other["error"]["code"], other["error"]["field"]) == (False, "bad_request", "id")


def test_the_refusal_does_not_evict_the_first_reply(scene_service):
    frames = _frames("echo", "rm-keep-1", {"n": 1})
    first = _exchange(scene_service, frames)
    assert _exchange(scene_service, _frames("echo", "rm-keep-1", {"n": 2}))["ok"] is False
    assert _exchange(scene_service, frames) == first


# ---------------------------------------------------------------------------- a long op still running


@pytest.fixture
def slow_service() -> Iterator[tuple[str, threading.Event]]:
    """A real Service on loopback whose long op `seed` waits for an event, so that it is surely in flight."""
    release = threading.Event()
    svc = Service("scene_server", "test")

    def seed(args: dict, buffers: dict) -> tuple[dict, dict]:
        release.wait(20)
        return {"args": args}, {}

    svc.register("seed", seed, idempotent=True)
    endpoint = svc.bind("tcp://127.0.0.1:0")
    th = threading.Thread(target=svc.serve_forever, daemon=True)
    th.start()
    yield endpoint, release
    release.set()
    svc.stop()
    th.join(timeout=5)


def test_a_resend_while_the_long_op_runs_gets_its_reply_and_other_args_are_refused(slow_service):
    endpoint, release = slow_service
    frames = _frames("seed", "rm-long-1", {"n": 3})
    first, resend = _req(endpoint), _req(endpoint)
    try:
        first.send_multipart(frames)
        deadline = time.monotonic() + 5
        while (
            _exchange(endpoint, _frames("info", f"rm-info-{time.monotonic()}", {}))["result"]["busy"]
            != "seed"
        ):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        resend.send_multipart(frames)
        other = _exchange(endpoint, _frames("seed", "rm-long-1", {"n": 4}))
        assert (other["ok"], other["error"]["code"], other["error"]["field"]) == (False, "bad_request", "id")
        release.set()
        assert first.poll(5000) and resend.poll(5000)
        a, b = json.loads(first.recv_multipart()[0]), json.loads(resend.recv_multipart()[0])
        assert a == b and a["ok"] is True and a["result"]["args"] == {"n": 3}
    finally:
        first.close(0)
        resend.close(0)
