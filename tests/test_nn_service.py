"""The NN service over a real socket: configuration through load, streaming train_frame, predict, save/load,
and clear errors for bad input while the server keeps serving. A private nn_server process per test module."""

import time

import numpy as np
import pytest
from nn_synth import synth_frames

from nn_server.online import OnlineTrainer, StreamConfig
from nn_server.trainer import InputConfig, TrainConfig, Trainer
from protocol.client import Client
from protocol.errors import RemoteError

CONFIG = {
    "model_config": {"name": "hourglass", "num_keypoints": 4, "features": 16},
    "input": {"height": 64, "width": 64},
    "heatmap": {"stride": 4, "sigma_px": 6.0},
    "train": {"batch_size": 4, "augment": False, "lr": 2e-3},
    "stream": {"min_fill": 4, "ring_capacity": 32, "intake_max": 8},
    "keypoints_sha256": "abc123",
}
K = [[60.0, 0, 31.5], [0, 60.0, 31.5], [0, 0, 1]]


@pytest.fixture(scope="module")
def nn(service_factory_module):
    c = Client(service_factory_module.endpoint, timeout_s=30)
    yield c
    c.close()


@pytest.fixture(scope="module")
def service_factory_module():
    from conftest import _stop, start_service

    sp = start_service("nn_server")
    yield sp
    _stop(sp)


def _err(fn) -> RemoteError:
    with pytest.raises(RemoteError) as ei:
        fn()
    return ei.value


def test_predict_without_a_model_is_not_ready(nn):
    e = _err(lambda: nn.call("predict", {}, {"image": np.zeros((64, 64, 3), np.uint8)}))
    assert e.code == "not_ready"
    assert nn.call("train_status")[0]["model"] is None


def test_stream_train_predict_save_load(nn, tmp_path):
    res, _ = nn.call("load", {"config": CONFIG})
    assert res["model"]["name"] == "hourglass" and res["model"]["uses_priors"] is False
    frames = synth_frames(8, seed=3)
    for i, s in enumerate(frames):
        r, _ = nn.call(
            "train_frame",
            {"frame_id": i, "K": K, "uv": s.uv.tolist(), "vis": s.vis.tolist(), "echo_target": True},
            {"image": s.image},
        )
        assert r["accepted"] and not r["duplicate"]
        # the service's heatmap target peaks where the keypoint was sent
        assert np.abs(np.array(r["target_uv"]) - s.uv).max() < 0.5
    again, _ = nn.call(
        "train_frame",
        {"frame_id": 0, "uv": frames[0].uv.tolist(), "vis": [3] * 4},
        {"image": frames[0].image},
    )
    assert again["accepted"] and again["duplicate"]
    deadline = time.monotonic() + 60
    while nn.call("train_status")[0]["step"] < 5:
        assert time.monotonic() < deadline, "training thread made no progress"
        time.sleep(0.2)
    st, _ = nn.call("train_status")
    assert st["frames_accepted"] == 8 and st["frames_duplicate"] == 1 and st["ring"]["size"] == 8
    assert st["training"] and st["loss"] > 0 and 0 <= st["fresh_fraction"] <= 1
    info, _ = nn.call("info")
    assert info["model"]["keypoints_sha256"] == "abc123" and info["uses_priors"] is False

    pr, bufs = nn.call(
        "predict", {"return_heatmaps": True, "keypoints_sha256": "abc123"}, {"image": frames[0].image}
    )
    assert len(pr["keypoints"]) == 4 and bufs["heatmaps"].shape == (4, 16, 16)
    for kp in pr["keypoints"]:
        cov = np.array(kp["cov"])
        assert cov.shape == (2, 2) and np.all(np.isfinite(kp["uv"])) and np.linalg.eigvalsh(cov).min() > 0

    sv, _ = nn.call("save", {"path": str(tmp_path / "m.ckpt"), "curve": True})
    assert (tmp_path / "m.ckpt").exists() and (tmp_path / "m.png").exists()
    ld, _ = nn.call("load", {"path": sv["path"]})
    assert ld["model"]["step"] == sv["step"]
    # The loaded model is the saved one: its predictions are those of the checkpoint rebuilt in this process
    # (a second frame, and the first again: the loaded model does not drift between requests).
    ref = Trainer.from_checkpoint(sv["path"])
    assert ref.step_count == sv["step"] >= 5
    for s in (frames[0], synth_frames(1, seed=11)[0], frames[0]):
        pr2, bufs2 = nn.call("predict", {"t": 1, "return_heatmaps": True}, {"image": s.image})
        want = ref.predict_arrays(s.image, bf16=False)
        np.testing.assert_allclose([kp["uv"] for kp in pr2["keypoints"]], want["uv"], atol=1e-4)
        np.testing.assert_allclose(bufs2["heatmaps"], np.clip(want["heatmaps"], 0, None), atol=1e-5)


def test_a_save_during_training_replies_the_step_inside_the_file(nn, tmp_path):
    nn.call("load", {"config": CONFIG})
    for i, s in enumerate(synth_frames(8, seed=5)):
        nn.call(
            "train_frame", {"frame_id": i, "uv": s.uv.tolist(), "vis": s.vis.tolist()}, {"image": s.image}
        )
    deadline = time.monotonic() + 60
    while nn.call("train_status")[0]["step"] < 2:
        assert time.monotonic() < deadline, "training thread made no progress"
        time.sleep(0.1)
    # training steps go on between the checkpoint and the reply; each reply must still name the file's step
    for i in range(10):
        sv, _ = nn.call("save", {"path": str(tmp_path / f"m{i}.ckpt")})
        assert Trainer.from_checkpoint(sv["path"]).step_count == sv["step"]


BAD_PREDICT = [
    ({}, {"image": np.zeros((64, 64, 4), np.uint8)}, "image"),
    ({}, {"image": np.zeros((4, 4, 3), np.uint8)}, "image"),
    ({}, {"image": np.zeros((0, 64, 3), np.uint8)}, "image"),
    ({}, {"image": np.zeros((64, 64, 3), np.float32)}, "image"),
    ({}, {}, "image"),
    ({}, {"image": np.zeros((64, 64, 3), np.uint8), "prior_uv": np.full((4, 2), np.nan)}, "prior_uv"),
    ({}, {"image": np.zeros((64, 64, 3), np.uint8), "prior_uv": np.zeros((3, 2))}, "prior_uv"),
    ({"box": [10, 10, 5, 20]}, {"image": np.zeros((64, 64, 3), np.uint8)}, "box"),
    ({"keypoints_sha256": "other"}, {"image": np.zeros((64, 64, 3), np.uint8)}, "keypoints_sha256"),
]

BAD_TRAIN = [
    ({"uv": [[1, 2]] * 4, "vis": [3] * 4}, "frame_id"),
    ({"frame_id": "x", "uv": [[1, 2]] * 3, "vis": [3] * 3}, "uv"),
    ({"frame_id": "x", "uv": [[1, 2]] * 4, "vis": [3] * 3}, "vis"),
    ({"frame_id": "x", "uv": [[1, 2]] * 4, "vis": [3, 3, 3, 9]}, "vis"),
    ({"frame_id": "x", "uv": [[1, 2]] * 4, "vis": [3] * 4, "K": [[0, 0, 0], [0, 1, 0], [0, 0, 1]]}, "K"),
    (
        {"frame_id": "x", "uv": [[1, 2]] * 4, "vis": [3] * 4, "model_config": {"name": "dream"}},
        "model_config",
    ),
]


def test_bad_input_gets_clear_errors_and_the_server_keeps_serving(nn):
    nn.call("load", {"config": CONFIG})
    for args, bufs, field in BAD_PREDICT:
        e = _err(lambda a=args, b=bufs: nn.call("predict", a, b))
        assert (e.code, e.field) == ("bad_request", field), (args, e)
        assert e.message
    img = np.zeros((64, 64, 3), np.uint8)
    for args, field in BAD_TRAIN:
        e = _err(lambda a=args: nn.call("train_frame", a, {"image": img}))
        assert (e.code, e.field) == ("bad_request", field), (args, e)
    e = _err(
        lambda: nn.call(
            "train_frame",
            {"frame_id": 1, "uv": [[1, 2]] * 4, "vis": [3] * 4},
            {"image": img, "prior_uv": np.full((4, 2), np.inf)},
        )
    )
    assert e.field == "prior_uv"
    e = _err(lambda: nn.call("load", {"path": "/nonexistent/m.ckpt"}))
    assert e.field == "path" and "no such" in e.message
    assert nn.call("ping")[0]["pong"] is True
    pr, _ = nn.call("predict", {}, {"image": img})
    assert len(pr["keypoints"]) == 4


def test_full_intake_answers_retry_after_without_blocking():
    t = Trainer(
        {"name": "hourglass", "num_keypoints": 4, "features": 16},
        InputConfig(64, 64),
        train_cfg=TrainConfig(augment=False),
    )
    online = OnlineTrainer(t, StreamConfig(intake_max=2, min_fill=1))  # thread not started: nothing drains
    s = synth_frames(1)[0]
    got = []
    for i in range(3):
        s.frame_id = str(i)
        got.append(online.submit(s))
    assert [g["accepted"] for g in got] == [True, True, False]
    assert got[2]["retry_after_ms"] > 0
    s.frame_id = "2"
    assert (
        online.submit(s)["accepted"] is False
    )  # a rejected frame id was not remembered, so it may come again
