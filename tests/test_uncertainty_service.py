"""MC-dropout predict over a real nn_server socket, from a checkpoint that carries a fitted calibration."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from nn_synth import synth_frames

from nn_server.trainer import InputConfig, TrainConfig, Trainer
from nn_server.uncertainty.calibration import calibrate_trainer
from nn_server.uncertainty.predict import predict_keypoints
from protocol.client import Client

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def calibrated_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    tr = Trainer(
        {"name": "hourglass", "num_keypoints": 4, "features": 16, "logvar_head": True},
        InputConfig(height=64, width=64),
        train_cfg=TrainConfig(augment=False, bf16="off", channels_last="off"),
        keypoints_sha256="abc123",
        keypoint_names=["a", "b", "c", "d"],
    )
    cal = calibrate_trainer(tr, synth_frames(12, seed=5), t=4)
    path = tr.save(tmp_path_factory.mktemp("ckpt") / "m.ckpt")
    return tr, cal, path


def test_predict_mc_over_the_socket_is_calibrated(nn_service, calibrated_checkpoint):
    tr, cal, path = calibrated_checkpoint
    image = synth_frames(1, seed=9, hw=(96, 128))[0].image
    with Client(nn_service, timeout_s=60) as c:
        c.call("load", {"path": str(path)})
        res, bufs = c.call("predict", {"t": 6, "seed": 3, "return_samples": True}, {"image": image})
        het, _ = c.call("predict", {"t": 6, "seed": 3, "method": "heteroscedastic"}, {"image": image})
    info = res["covariance"]
    assert info["method"] == "moments" and info["calibrated"] is True and info["t"] == 6 and info["p"] == 0.1
    assert info["scale"] == pytest.approx(cal.scales["moments"])
    assert het["covariance"]["scale"] == pytest.approx(cal.scales["heteroscedastic"])
    assert bufs["samples"].shape == (6, 4, 2)
    uv = np.array([kp["uv"] for kp in res["keypoints"]])
    np.testing.assert_allclose(uv, bufs["samples"].mean(axis=0), atol=1e-9)
    assert [kp["name"] for kp in res["keypoints"]] == ["a", "b", "c", "d"]

    # The same request in-process, uncalibrated, through the transform the service reports: the service's
    # covariance is the stored scale times it.
    from nn_server.trainer import Sample

    prep = tr.prepare(Sample(image, np.zeros((4, 2)), np.zeros(4, int)), train=False)
    tf = res["input_transform"]
    raw = predict_keypoints(
        tr.model,
        tr.input_tensor([prep]),
        tr.heatmap,
        t=6,
        generator_seed=3,
        crop_scale=tf["scale"],
        crop_offset=tf["offset"],
        apply_calibration=False,
    )
    np.testing.assert_allclose(uv, [kp["uv"] for kp in raw["keypoints"]], atol=1e-6)
    for a, b in zip(raw["keypoints"], res["keypoints"]):
        np.testing.assert_allclose(b["cov"], cal.scales["moments"] * np.array(a["cov"]), rtol=1e-6)
