"""MC-dropout predict over a real nn_server socket, from a checkpoint that carries a fitted calibration."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _strong_kite import train_kite_net
from nn_synth import synth_frames

from nn_server.uncertainty.calibration import calibrate_trainer
from protocol.client import Client

torch.set_num_threads(1)

T = 6  # MC passes, the same for calibration and prediction


@pytest.fixture(scope="module")
def calibrated_checkpoint(tmp_path_factory):
    # A tiny net trained on the procedural kite (tests/_strong_kite.py), calibrated on its own held-out split
    # (60 frames: with 20 the fitted scale moved the held-out coverage by up to 0.15 between training runs).
    tr = train_kite_net(
        (64, 64), model={"logvar_head": True}, keypoints_sha256="abc123", keypoint_names=["a", "b", "c", "d"]
    )
    cal = calibrate_trainer(tr, synth_frames(60, seed=5), t=T)
    path = tr.save(tmp_path_factory.mktemp("ckpt") / "m.ckpt")
    return cal, path


def _d2_over_the_socket(c: Client, frames) -> tuple[np.ndarray, dict, dict]:
    """Mahalanobis d**2 of every keypoint of these frames, computed here from the service's uv and cov."""
    d2 = []
    for i, s in enumerate(frames):
        res, bufs = c.call("predict", {"t": T, "seed": i, "return_samples": True}, {"image": s.image})
        uv = np.array([kp["uv"] for kp in res["keypoints"]])
        cov = np.array([kp["cov"] for kp in res["keypoints"]])
        e = uv - s.uv
        d2.extend(np.einsum("ki,kij,kj->k", e, np.linalg.inv(cov), e))
    return np.array(d2), res, bufs


def test_predict_mc_over_the_socket_is_calibrated(nn_service, calibrated_checkpoint):
    cal, path = calibrated_checkpoint
    with Client(nn_service, timeout_s=60) as c:
        c.call("load", {"path": str(path)})
        d2_cal, _, _ = _d2_over_the_socket(c, synth_frames(60, seed=5))  # the calibration frames
        d2, res, bufs = _d2_over_the_socket(c, synth_frames(60, seed=9))  # neither trained nor calibrated on
        s = synth_frames(1, seed=9)[0]
        het, _ = c.call("predict", {"t": T, "seed": 3, "method": "heteroscedastic"}, {"image": s.image})
    info = res["covariance"]
    assert info["method"] == "moments" and info["calibrated"] is True and info["t"] == T and info["p"] == 0.1
    assert info["scale"] == pytest.approx(cal.scales["moments"])
    assert het["covariance"]["scale"] == pytest.approx(cal.scales["heteroscedastic"])
    assert bufs["samples"].shape == (T, 4, 2)
    assert [kp["name"] for kp in res["keypoints"]] == ["a", "b", "c", "d"]
    uv = np.array([kp["uv"] for kp in res["keypoints"]])
    np.testing.assert_allclose(uv, bufs["samples"].mean(axis=0), atol=1e-9)

    # Coverage at s = 1 (what calibration matches): the fraction of keypoints within Mahalanobis radius 1 is
    # 1 - exp(-1/2) = 0.393 for a right covariance. On the calibration frames the service must reproduce the
    # fitted scale's coverage (measured 0.396; the MC seeds differ from the fit's); on fresh frames it
    # generalises within 0.15 (measured 0.49-0.51: 60 frames of 4 correlated keypoints each, uncalibrated 0.89).
    ideal = 1 - np.exp(-0.5)
    cover = {"calibration": float(np.mean(d2_cal <= 1.0)), "held_out": float(np.mean(d2 <= 1.0))}
    print(f"coverage at s = 1: {cover} (ideal {ideal:.3f})")
    assert abs(cover["calibration"] - ideal) <= 0.05
    assert abs(cover["held_out"] - ideal) <= 0.15
    # ...tolerances that an infinite (coverage 1) or a zero (coverage 0) covariance cannot meet, nor one off by
    # 4x either way.
    for k in (1e-9, 0.25, 4.0, 1e9):
        assert abs(np.mean(d2_cal / k <= 1.0) - ideal) > 0.05, k
        assert abs(np.mean(d2 / k <= 1.0) - ideal) > 0.15, k
