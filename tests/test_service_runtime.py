"""Service start-up, shutdown, ping/info/echo, and the client's Lazy Pirate behaviour against real processes."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from protocol.client import Client
from protocol.errors import RemoteError, ServiceTimeout
from protocol.ops import OPS
from tests.conftest import REPO


@pytest.mark.parametrize("module", ["scene_server", "nn_server"])
def test_service_prints_ready_line_and_answers_ping_info_echo(module, service_factory):
    sp = service_factory(module)
    assert sp.ready["service"] == module and sp.ready["pid"] == sp.proc.pid
    assert sp.endpoint.startswith("tcp://127.0.0.1:") and not sp.endpoint.endswith(":0")
    with Client(sp.endpoint) as c:
        assert c.ping()["pong"] is True
        info, _ = c.call("info")
        assert info["service"] == module and info["protocol_versions"] == [1]
        assert info["uptime_s"] >= 0 and info["version"] == sp.ready["version"]
        names = {o["name"]: o["idempotent"] for o in info["ops"]}
        assert {"ping", "info", "echo"} <= set(names)
        assert all(OPS[n].service in ("*", module) for n in names)
        a = np.random.default_rng(0).standard_normal((17, 13))
        result, bufs = c.call("echo", {"note": "x"}, {"a": a})
        assert np.array_equal(bufs["a"], a)
        assert result["sha256"]["a"] == hashlib.sha256(a.tobytes()).hexdigest()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_shuts_the_service_down_cleanly(sig, service_factory):
    sp = service_factory("scene_server")
    sp.proc.send_signal(sig)
    assert sp.proc.wait(timeout=10) == 0


def test_default_bind_matches_the_contract():
    out = subprocess.run(
        [sys.executable, "-m", "scene_server", "--help"], cwd=REPO, capture_output=True, text=True, timeout=60
    ).stdout
    assert "tcp://127.0.0.1:5555" in out
    out = subprocess.run(
        [sys.executable, "-m", "nn_server", "--help"], cwd=REPO, capture_output=True, text=True, timeout=60
    ).stdout
    assert "tcp://127.0.0.1:5556" in out


def test_unknown_op_is_an_error_and_the_service_keeps_serving(scene_service):
    with Client(scene_service) as c:
        with pytest.raises(RemoteError) as e:
            c.call("train_frame")  # an nn op, not served here
        assert e.value.code == "unknown_op" and e.value.field == "op"
        assert c.ping()["pong"]


def test_kill_9_mid_request_times_out_within_deadline_then_recovers(service_factory):
    sp = service_factory("scene_server")
    port = sp.endpoint.rsplit(":", 1)[1]
    c = Client(sp.endpoint, retries=2)
    assert c.ping()["pong"]
    os.kill(sp.proc.pid, signal.SIGSTOP)  # stopped, it cannot answer: the request stays pending
    killed_at = []

    def kill9() -> None:
        os.kill(sp.proc.pid, signal.SIGKILL)
        killed_at.append(time.monotonic())

    import threading

    timer = threading.Timer(0.3, kill9)  # lands during the first of the two 0.5 s attempts
    t0 = time.monotonic()
    timer.start()
    with pytest.raises(ServiceTimeout) as e:
        c.call("echo", {}, {"a": np.zeros(3)}, timeout_s=0.5)  # echo is idempotent: 2 attempts of 0.5 s
    elapsed = time.monotonic() - t0
    timer.join()
    assert killed_at and killed_at[0] - t0 < 0.5  # the kill landed while the request was pending
    assert sp.proc.wait(timeout=5) == -signal.SIGKILL
    assert 2 * 0.5 <= elapsed < 2 * 0.5 + 0.5, f"took {elapsed:.2f} s"
    assert sp.endpoint in str(e.value) and "2 attempts" in str(e.value)
    sp2 = service_factory("scene_server", bind=f"tcp://127.0.0.1:{port}")
    assert sp2.endpoint == sp.endpoint
    assert c.call("echo", {}, {"a": np.ones(3)})[1]["a"].tolist() == [1.0, 1.0, 1.0]
    c.close()


def test_non_idempotent_ops_are_not_resent(service_factory):
    sp = service_factory("scene_server")
    c = Client(sp.endpoint, retries=3)
    os.kill(sp.proc.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    with pytest.raises(ServiceTimeout) as e:
        c.request("not-an-op", timeout_s=0.3)  # unknown to the op table, so treated as non-idempotent
    assert time.monotonic() - t0 < 0.3 + 0.4 and "1 attempt" in str(e.value)
    os.kill(sp.proc.pid, signal.SIGCONT)
    c.close()


def test_repeated_id_is_answered_from_memory(scene_service):
    with Client(scene_service) as c:
        first = c.request("info", id="same-id-1")
        time.sleep(0.05)
        again = c.request("info", id="same-id-1")
        assert again.result["uptime_s"] == first.result["uptime_s"]  # the op did not run again
        fresh = c.request("info")
        assert fresh.result["uptime_s"] > first.result["uptime_s"]


def test_ping_and_info_answer_at_once_while_a_long_op_runs_and_a_second_long_op_is_busy(
    service_factory, tmp_path
):
    import threading

    import trimesh

    mesh_path = tmp_path / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=5, radius=0.05).export(mesh_path)
    sp = service_factory("scene_server")
    with Client(sp.endpoint) as c:
        mesh_id = c.call("load_mesh", {"path": str(mesh_path), "units": "m"})[0]["mesh_id"]
    outcome: dict = {}

    def long_seed() -> None:
        with Client(sp.endpoint) as c:
            t0 = time.monotonic()
            outcome["result"] = c.call(
                "seed", {"mesh_id": mesh_id, "method": "random", "n": 12, "views": 400}, timeout_s=120
            )[0]
            outcome["seconds"] = time.monotonic() - t0

    th = threading.Thread(target=long_seed)
    th.start()
    with Client(sp.endpoint) as c:
        deadline = time.monotonic() + 10
        while c.call("info")[0]["busy"] != "seed":  # wait until the seed is surely running
            assert time.monotonic() < deadline
            time.sleep(0.02)
        latencies = []
        for _ in range(5):
            t0 = time.monotonic()
            assert c.ping(timeout_s=1.0)["pong"]
            latencies.append(time.monotonic() - t0)
        with pytest.raises(RemoteError) as e:
            c.call("load_mesh", {"path": str(mesh_path), "units": "m"})
        assert e.value.code == "busy" and e.value.error["retry_after_ms"] >= 50
        busy_seen = c.call("info")[0]["busy"]
    th.join(timeout=120)
    assert max(latencies) < 0.25, latencies
    assert busy_seen == "seed"  # the seed was still running after all those pings
    assert len(outcome["result"]["keypoints"]["keypoints"]) == 12


def test_a_service_started_for_a_process_stops_when_that_process_dies():
    launcher = (
        f"import os, sys; sys.path.insert(0, {str(REPO)!r})\n"
        "from tests.conftest import start_service\n"
        "sp = start_service('scene_server')\n"
        "print(sp.proc.pid, flush=True)\n"
        "os._exit(0)  # dies without stopping its service\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", launcher],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    pid = int(out.stdout.strip().splitlines()[-1])
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.kill(pid, signal.SIGKILL)
    pytest.fail("the orphaned service kept running")


def test_a_resent_train_frame_is_not_applied_twice(service_factory):
    sp = service_factory("nn_server")
    image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    args = {
        "frame_id": 7,
        "uv": [[10.0, 12.0], [40.0, 33.5]],
        "vis": [3, 3],
        "model_config": {"name": "hourglass", "features": 16},
        "input": {"height": 64, "width": 64, "mode": "full"},
    }
    with Client(sp.endpoint) as c:
        first = c.request("train_frame", args, {"image": image}, id="tf-once", timeout_s=60)
        assert first.ok and first.result["accepted"] and not first.result["duplicate"]
        # a Lazy Pirate resend: same request id, answered from the reply memory, byte for byte
        again = c.request("train_frame", args, {"image": image}, id="tf-once")
        assert again.header == first.header
        status = c.call("train_status")[0]
        assert (status["frames_received"], status["frames_accepted"]) == (1, 1)
        # the same frame under a new request id is recognised by its frame id
        dup = c.call("train_frame", args, {"image": image})[0]
        assert dup["duplicate"] is True
        status = c.call("train_status")[0]
        assert status["frames_accepted"] == 1 and status["frames_duplicate"] == 1


def test_the_reply_memory_keeps_small_replies_and_a_byte_budget():
    from protocol import envelope as E
    from protocol.service import REPLY_MEMORY, REPLY_MEMORY_BYTES, Service

    svc = Service("scene_server", "test")
    digest = b"d" * 16
    for i in range(REPLY_MEMORY + 10):
        svc._remember(f"id-{i}", digest, E.encode_reply("ping", f"id-{i}", {"pong": True}))
    assert len(svc._replies) == REPLY_MEMORY and "id-0" not in svc._replies and "id-265" in svc._replies
    big = np.zeros(REPLY_MEMORY_BYTES // 8, np.uint8)  # 8 MiB: within a quarter of the budget
    for i in range(12):
        svc._remember(f"big-{i}", digest, E.encode_reply("echo", f"big-{i}", {}, {"a": big}))
    assert (
        svc._replies_bytes <= REPLY_MEMORY_BYTES and "big-11" in svc._replies and "big-0" not in svc._replies
    )
    svc._remember(
        "huge", digest, E.encode_reply("echo", "huge", {}, {"a": np.zeros(REPLY_MEMORY_BYTES // 2, np.uint8)})
    )
    assert "huge" not in svc._replies
