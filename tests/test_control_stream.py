"""A short real stream: a scene worker process renders frames and sends them over ZeroMQ to a real nn_server
process, which trains a tiny hourglass on them."""

from __future__ import annotations

import time

import numpy as np
import pytest
from _control_common import small_config, write_object

from clients.stream import StreamError, StreamOptions, stream

N_FRAMES = 16
TINY = {
    "model_config": {"name": "hourglass", "features": 32},
    "input": {"height": 64, "width": 64},
    "train": {"augment": False, "lr": 3e-3, "batch_size": 8},
    "stream": {"min_fill": 8, "ring_capacity": N_FRAMES, "intake_max": 4},
}


def _config():
    # 96x96 frames, a plain background, rotations within +-25 deg: a task a tiny model learns in ~100 steps
    return small_config(
        width=96,
        height=96,
        fx=180.0,
        fy=180.0,
        cx=47.5,
        cy=47.5,
        distance_range_m=(0.45, 0.5),
        occluder_probability=0.0,
        n_distractors_range=(0, 0),
        max_truncation=0.0,
        procedural_kinds=("solid",),
        rotation_mode="bounds",
        yaw_range_deg=(-25, 25),
        pitch_range_deg=(-25, 25),
        roll_range_deg=(-25, 25),
    )


@pytest.fixture(scope="module")
def obj(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("streamobj")
    mesh, kp, xyz = write_object(tmp, n_kp=6)
    return tmp, mesh, kp, xyz


def _ground_truth(mesh, xyz, cfg, n):
    from scene_server.control.groundtruth import render_frame
    from scene_server.control.randomize import for_mesh, sample_frame
    from scene_server.mesh import load_mesh
    from scene_server.render import Renderer

    lm = load_mesh(mesh, "m")
    c = for_mesh(cfg, lm.mesh)
    with Renderer(cfg.width, cfg.height) as r:
        return {i: render_frame(r, sample_frame(c, 0, i), lm.mesh, xyz) for i in range(n)}


def test_stream_trains_on_what_it_sends(obj, service_factory):
    from protocol.client import Client

    tmp, mesh, kp, xyz = obj
    cfg = _config()
    nn = service_factory("nn_server")
    out = tmp / "model.pt"
    s = stream(
        StreamOptions(
            mesh=str(mesh),
            keypoints=str(kp),
            out=str(out),
            frames=N_FRAMES,
            workers=1,
            units="m",
            config=cfg,
            nn=nn.endpoint,
            train_args={**TINY, "echo_target": True},
            keep_replies=True,
            save_every_s=1e9,
            progress=False,
        )
    )
    assert s["frames_sent"] == N_FRAMES and out.exists() and (tmp / "model.loss.png").exists()
    gts = _ground_truth(mesh, xyz, cfg, N_FRAMES)

    # every frame the service took: its heatmap target peaks where the keypoint was sent
    assert len(s["replies"]) == N_FRAMES
    n_checked = 0
    for rep in s["replies"]:
        gt = gts[int(rep["frame_id"].split(":")[1])].instances[0]
        for j, t in enumerate(rep["target_uv"]):
            if t is None:
                assert gt.vis[j] == 0
                continue
            assert np.hypot(*(np.asarray(t) - gt.uv[j])) < 0.5
            n_checked += 1
    assert n_checked >= N_FRAMES * 4

    # it keeps training on its replay ring; then its keypoints on 10 ring frames are mostly within 4 px
    c = Client(nn.endpoint)
    # measured in-process with these settings: 24/38 within 4 px at 130 steps, 32/38 at 260
    deadline = time.monotonic() + 180
    while c.call("train_status", timeout_s=15.0)[0]["step"] < 250:
        assert time.monotonic() < deadline, "the trainer did not reach 250 steps in 180 s"
        time.sleep(0.5)
    ring_ids = list(range(N_FRAMES - 10, N_FRAMES))
    good = total = const_good = 0
    mean_uv = np.mean([gts[i].instances[0].uv for i in ring_ids], axis=0)
    for i in ring_ids:
        g = gts[i]
        res, _ = c.call("predict", {"t": 1}, {"image": g.rgb})
        uv = np.asarray([k["uv"] for k in res["keypoints"]])
        inst = g.instances[0]
        v = inst.vis == 3
        good += int((np.hypot(*(uv - inst.uv).T)[v] < 4.0).sum())
        const_good += int((np.hypot(*(mean_uv - inst.uv).T)[v] < 4.0).sum())
        total += int(v.sum())
    c.close()
    assert total >= 20
    assert good >= total / 2, f"{good}/{total} visible keypoints within 4 px"
    assert good > const_good, "no better than predicting each keypoint's mean position"

    # a restarted service: the same command resumes from the checkpoint it saved
    saved_step = s["saved"]["step"]
    nn2 = service_factory("nn_server")
    s2 = stream(
        StreamOptions(
            mesh=str(mesh),
            keypoints=str(kp),
            out=str(out),
            frames=4,
            workers=1,
            units="m",
            config=cfg,
            nn=nn2.endpoint,
            train_args=TINY,
            save_every_s=1e9,
            progress=False,
        )
    )
    assert s2["resumed"] and s2["status"]["step"] >= saved_step > 0
    assert s2["status"]["ring"]["size"] == 4  # the ring starts empty: it is not persisted


def test_nn_service_killed_mid_stream_is_reported(obj, service_factory):
    import threading

    from protocol.client import Client

    tmp, mesh, kp, _ = obj
    nn = service_factory("nn_server")
    caught: list[BaseException] = []

    def run() -> None:
        try:
            stream(
                StreamOptions(
                    mesh=str(mesh),
                    keypoints=str(kp),
                    out=str(tmp / "dead.pt"),
                    frames=10_000,
                    units="m",
                    config=_config(),
                    nn=nn.endpoint,
                    train_args=TINY,
                    progress=False,
                    dead_after_s=5.0,
                )
            )
        except BaseException as e:  # noqa: BLE001 - handed to the test thread
            caught.append(e)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    c = Client(nn.endpoint)
    deadline = time.monotonic() + 60
    # the service builds its model on the first frame, which can hold its socket loop for seconds
    while c.call("train_status", timeout_s=15.0)[0].get("frames_received", 0) < 3:
        assert time.monotonic() < deadline and th.is_alive(), caught
        time.sleep(0.2)
    c.close()
    nn.kill()
    th.join(timeout=60)
    assert not th.is_alive(), "the stream did not notice that the NN service died"
    assert caught and isinstance(caught[0], StreamError), caught
    assert "NN service" in str(caught[0]) and "rerun" in str(caught[0])


def test_unreachable_nn_service_is_reported(obj, monkeypatch):
    monkeypatch.setenv("KEYLOC_PING_TIMEOUT", "0.5")
    tmp, mesh, kp, _ = obj
    with pytest.raises(StreamError, match="does not answer"):
        stream(
            StreamOptions(
                mesh=str(mesh),
                keypoints=str(kp),
                out=str(tmp / "none.pt"),
                frames=2,
                units="m",
                config=_config(),
                nn="tcp://127.0.0.1:9",
                train_args=TINY,
                progress=False,
            )
        )
