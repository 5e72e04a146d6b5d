"""`keyloc stream --kind frame`: a scene service renders full frames and sends them over ZeroMQ to a real
nn_server process, which trains a tiny hourglass on them (the single-network path; the two-stage path is in
tests/test_stream_scene.py). Accuracy is measured on frames the trainer never saw, and a resumed model predicts
what its checkpoint predicts."""

from __future__ import annotations

import time

import numpy as np
import pytest
from _control_common import small_config, write_object

from clients.stream import StreamError, StreamOptions, stream

N_FRAMES = 48
TINY = {
    "model_config": {"name": "hourglass", "features": 32},
    "input": {"height": 64, "width": 64},
    "train": {"augment": False, "lr": 3e-3, "batch_size": 8},
    "stream": {"min_fill": 8, "ring_capacity": N_FRAMES, "intake_max": 4},
}


def _config():
    # 96x96 frames, a plain background, rotations within +-25 deg: a task a tiny model learns in ~200 steps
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


def _frames(mesh, xyz, cfg, seed, n):
    from keyloc.control.groundtruth import render_frame
    from keyloc.control.randomize import for_mesh, sample_frame
    from keyloc.mesh import load_mesh
    from keyloc.render.renderer import Renderer

    lm = load_mesh(mesh, "m")
    c = for_mesh(cfg, lm.mesh)
    with Renderer(cfg.width, cfg.height) as r:
        return [render_frame(r, sample_frame(c, seed, i), lm.mesh, xyz) for i in range(n)]


def _opts(tmp, mesh, kp, nn, scene, frames):
    return StreamOptions(
        mesh=str(mesh), keypoints=str(kp), out=str(tmp / "model.pt"), frames=frames, units="m", config=_config(),
        nn=nn, scene=scene, kind="frame", train_args=TINY, save_every_s=1e9, progress=False,
    )  # fmt: skip


def test_a_frame_stream_from_a_scene_service_learns_keypoints_on_unseen_frames(obj, service_factory):
    from nn_server.trainer import Trainer
    from protocol.client import Client

    tmp, mesh, kp, xyz = obj
    nn = service_factory("nn_server")
    scene = service_factory("scene_server")
    s = stream(_opts(tmp, mesh, kp, nn.endpoint, [scene.endpoint], N_FRAMES))
    assert s["frames_sent"] == N_FRAMES and (tmp / "model.pt").exists() and (tmp / "model.loss.png").exists()
    assert list(s["workers"]) == [scene.endpoint] and s["workers"][scene.endpoint]["frames"] == N_FRAMES

    # the trainer keeps going on its replay ring; then it is judged on 12 frames of another seed
    c = Client(nn.endpoint)
    deadline = time.monotonic() + 180
    while c.call("train_status", timeout_s=15.0)[0]["step"] < 250:
        assert time.monotonic() < deadline, "the trainer did not reach 250 steps in 180 s"
        time.sleep(0.5)
    c.call("save", {"path": str(tmp / "judged.pt")})
    unseen = _frames(mesh, xyz, _config(), 99, 12)
    seen_mean = np.mean([f.instances[0].uv for f in _frames(mesh, xyz, _config(), 0, N_FRAMES)], axis=0)
    good = const_good = total = 0
    for f in unseen:
        res, _ = c.call("predict", {"t": 1}, {"image": f.rgb})
        uv = np.asarray([k["uv"] for k in res["keypoints"]])
        inst = f.instances[0]
        v = inst.vis == 3
        good += int((np.hypot(*(uv - inst.uv).T)[v] < 4.0).sum())
        const_good += int((np.hypot(*(seen_mean - inst.uv).T)[v] < 4.0).sum())
        total += int(v.sum())
    c.close()
    assert total >= 30
    print(f"unseen: model {good}/{total}, constant {const_good}/{total} within 4 px")
    assert good >= 0.25 * total, f"{good}/{total} visible keypoints of unseen frames within 4 px"
    assert good >= 3 * max(const_good, 1), f"model {good}, the training frames' mean position {const_good}"

    # a restarted service loads the checkpoint and predicts exactly what the checkpoint predicts in-process
    nn2 = service_factory("nn_server")
    with Client(nn2.endpoint) as c2:
        c2.call("load", {"path": str(tmp / "judged.pt")})
        res, _ = c2.call("predict", {"t": 1}, {"image": unseen[0].rgb})
    ref = Trainer.from_checkpoint(tmp / "judged.pt").predict_arrays(unseen[0].rgb)
    assert np.abs(np.asarray([k["uv"] for k in res["keypoints"]]) - ref["uv"]).max() < 1e-4

    # and the same command resumes from the checkpoint it saved
    saved_step = s["saved"]["step"]
    s2 = stream(_opts(tmp, mesh, kp, nn2.endpoint, [scene.endpoint], 8))
    assert s2["resumed"] and s2["status"]["step"] >= saved_step > 0
    assert s2["status"]["ring"]["size"] == 8  # the ring starts empty: it is not persisted


def test_unreachable_nn_service_is_reported(obj, monkeypatch):
    monkeypatch.setenv("KEYLOC_PING_TIMEOUT", "0.5")
    tmp, mesh, kp, _ = obj
    opts = _opts(tmp, mesh, kp, "tcp://127.0.0.1:9", ["tcp://127.0.0.1:9"], 2)
    with pytest.raises(StreamError, match="does not answer"):
        stream(opts)
