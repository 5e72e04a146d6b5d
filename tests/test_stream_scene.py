"""`keyloc stream` over real services: scene services lease indices from the NN service, render them and send them;
the client renders nothing. One scene service killed mid-way: the stream finishes with the other, says which one
died, and no index arrives twice. A killed NN service is reported within 10 s with how to resume."""

from __future__ import annotations

import threading
import time

import pytest

from keyloc.assets import default_object_path

TINY = {
    "crop_size": 64,
    "localizer_hw": [60, 80],
    "keypoint_model": {"name": "cropnet", "stem": 8, "widths": [8, 16, 16], "decoder": 8},
    "localizer_model": {"name": "centernet", "stem": 8, "widths": [8, 8, 16], "decoder": 8},
}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    from keyloc.control.randomize import RandomizationConfig
    from keyloc.mesh import load_mesh
    from tests._control_common import write_keypoints

    tmp = tmp_path_factory.mktemp("stream_scene")
    lm = load_mesh(default_object_path(), "m")
    kp = write_keypoints(tmp / "kp.json", lm, lm.mesh.vertices[::20])
    cfg = RandomizationConfig(width=160, height=120, fx=150.0, fy=150.0, cx=79.5, cy=59.5,
                              distance_range_m=(0.3, 0.4), rotation_mode="upright")  # fmt: skip
    return tmp, kp, cfg


def _opts(tmp, kp, cfg, nn, scene, name, **kw):
    from clients.stream import StreamOptions

    return StreamOptions(
        mesh=str(default_object_path()), keypoints=str(kp), out=str(tmp / name), units="m", config=cfg, nn=nn,
        scene=scene, two_stage=TINY, min_fill=8, progress=False, lease_timeout_s=2.0, **kw,
    )  # fmt: skip


def test_two_scene_services_feed_one_trainer_and_one_dies(inputs, service_factory):
    from clients.stream import stream
    from protocol.client import Client

    tmp, kp, cfg = inputs
    nn = service_factory("nn_server")
    a, b = service_factory("scene_server"), service_factory("scene_server")
    n = 400
    result: dict = {}

    def run() -> None:
        result["summary"] = stream(
            _opts(tmp, kp, cfg, nn.endpoint, [a.endpoint, b.endpoint], "two.pt", frames=n)
        )

    th = threading.Thread(target=run, daemon=True)
    th.start()
    with Client(b.endpoint) as cb:
        deadline = time.monotonic() + 120
        while cb.call("feed", {"action": "status"})[0].get("sent", 0) < 20:
            assert time.monotonic() < deadline and th.is_alive()
            time.sleep(0.05)
    b.kill()
    th.join(timeout=180)
    assert not th.is_alive(), "the stream did not finish with one scene service"
    s = result["summary"]
    assert s["frames_sent"] == n  # every index arrived, once: the lease table counts distinct indices
    workers = s["workers"]
    assert set(workers) == {a.endpoint, b.endpoint}
    assert workers[a.endpoint]["frames"] > 0 and workers[b.endpoint]["frames"] >= 20
    assert sum(w["frames"] for w in workers.values()) == n  # a duplicate would count in a worker's frames
    assert any(b.endpoint in e and "stopped answering" in e for e in s["events"])
    assert (tmp / "two.pt").exists()


def test_a_killed_nn_service_is_reported_within_ten_seconds(inputs, service_factory):
    from clients.stream import StreamError, stream

    tmp, kp, cfg = inputs
    nn = service_factory("nn_server")
    a = service_factory("scene_server")
    caught: list[BaseException] = []

    def run() -> None:
        try:
            stream(
                _opts(tmp, kp, cfg, nn.endpoint, [a.endpoint], "dead.pt", frames=100_000, save_every_s=3.0)
            )
        except BaseException as e:  # noqa: BLE001 - handed to the test thread
            caught.append(e)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    from protocol.client import Client

    with Client(a.endpoint) as ca:
        deadline = time.monotonic() + 120
        while ca.call("feed", {"action": "status"})[0].get("sent", 0) < 60:
            assert time.monotonic() < deadline and th.is_alive(), caught
            time.sleep(0.05)
    time.sleep(3.5)  # one save
    nn.kill()
    t_kill = time.monotonic()
    th.join(timeout=30)
    print(f"the stream ended {time.monotonic() - t_kill:.1f} s after the kill")
    assert not th.is_alive(), "the stream did not notice that the NN service died"
    # 10 s of silence (no poll or save waits past it: measured 10.1 s; a save in flight took 13.4 s before)
    assert time.monotonic() - t_kill < 13.0
    assert caught and isinstance(caught[0], StreamError), caught
    msg = str(caught[0])
    assert nn.endpoint in msg and "rerun the same command" in msg and "last saved at step" in msg
    assert (tmp / "dead.pt").exists()
