"""predict_keypoints (nn_server.uncertainty.predict) on part 1's hourglass: format, frames, calibration, methods."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nn_server import heatmaps as hm
from nn_server.nets.hourglass import HourglassConfig, HourglassNet
from nn_server.uncertainty import covariance as C
from nn_server.uncertainty.mc_dropout import deterministic_forward, mc_forward
from nn_server.uncertainty.predict import predict_keypoints

torch.set_num_threads(1)
SPEC = {"stride": 4, "sigma_px": 8.0, "decoder": "dark"}


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    model = HourglassNet(HourglassConfig(num_keypoints=3, features=16, logvar_head=True))
    model.eval()
    return model, torch.rand(1, 3, 64, 64)


def test_result_format_is_the_contract(net):
    model, x = net
    r = predict_keypoints(model, x, SPEC, t=5, names=["a", "b", "c"])
    json.dumps({k: r[k] for k in ("keypoints", "covariance", "timing_ms")})
    assert [kp["name"] for kp in r["keypoints"]] == ["a", "b", "c"]
    for kp in r["keypoints"]:
        assert set(kp) == {"name", "uv", "cov", "score", "visible_pred"}
        cov = np.array(kp["cov"])
        assert cov.shape == (2, 2) and np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert r["covariance"]["method"] == "moments" and r["covariance"]["calibrated"] is False
    assert r["covariance"]["t"] == 5 and r["covariance"]["p"] == 0.1


def test_uv_is_the_mean_of_the_decoded_passes(net):
    model, x = net
    r = predict_keypoints(model, x, SPEC, t=6, generator_seed=4, return_samples=True, return_belief=True)
    heat = mc_forward(model, x, t=6, seed=4).heatmaps[:, 0]
    samples, _ = hm.decode(heat, 4)
    np.testing.assert_allclose(r["samples"], samples)
    np.testing.assert_allclose([kp["uv"] for kp in r["keypoints"]], samples.mean(0))
    belief = heat.clamp_min(0).mean(0).numpy()
    np.testing.assert_allclose(r["belief"], belief, rtol=1e-6)
    uv_cell = hm.image_to_heatmap(samples.mean(0)[1], 4)
    np.testing.assert_allclose(r["keypoints"][1]["cov"], C.moments(belief[1], uv_cell, 4), rtol=1e-6)


def test_crop_and_resize_carry_through(net):
    model, x = net
    base = predict_keypoints(model, x, SPEC, t=4, return_samples=True)
    r = predict_keypoints(model, x, SPEC, t=4, crop_scale=2.0, crop_offset=(100.0, 50.0), return_samples=True)
    for a, b in zip(base["keypoints"], r["keypoints"]):
        np.testing.assert_allclose(b["uv"], (np.array(a["uv"]) + 0.5) / 2.0 - 0.5 + [100.0, 50.0])
        np.testing.assert_allclose(b["cov"], np.array(a["cov"]) / 4.0)
    np.testing.assert_allclose(r["samples"], (base["samples"] + 0.5) / 2.0 - 0.5 + [100.0, 50.0])


def test_calibration_applied_by_default_and_recorded(net):
    model, x = net
    cal = {"scales": {"moments": 3.0, "explicit": 0.5}, "obs_var_px2": 0.2}
    raw = predict_keypoints(model, x, SPEC, t=4, calibration=cal, apply_calibration=False)
    r = predict_keypoints(model, x, SPEC, t=4, calibration=cal)
    assert r["covariance"]["calibrated"] is True and r["covariance"]["scale"] == 3.0
    assert raw["covariance"]["calibrated"] is False
    for a, b in zip(raw["keypoints"], r["keypoints"]):
        np.testing.assert_allclose(b["cov"], 3.0 * np.array(a["cov"]))


def test_explicit_with_one_pass_is_the_observation_noise(net):
    model, x = net
    r = predict_keypoints(
        model, x, SPEC, t=1, method="explicit", calibration={"scales": {}, "obs_var_px2": 0.7}
    )
    for kp in r["keypoints"]:
        np.testing.assert_allclose(kp["cov"], 0.7 * np.eye(2))
    uv, _ = hm.decode(deterministic_forward(model, x).heatmaps[0, 0], 4)
    np.testing.assert_allclose([kp["uv"] for kp in r["keypoints"]], uv)
    assert r["covariance"]["p"] == 0.0


def test_heteroscedastic_adds_the_predicted_variance(net):
    # part 1 initialises the logvar head at 0, so sigma^2 = 1 px^2 everywhere: cov = sample cov + I.
    model, x = net
    r = predict_keypoints(model, x, SPEC, t=5, method="heteroscedastic", return_samples=True)
    for j, kp in enumerate(r["keypoints"]):
        np.testing.assert_allclose(kp["cov"], C.sample_covariance(r["samples"][:, j]) + np.eye(2), atol=1e-9)


def test_missing_ingredients_are_refused(net):
    model, x = net
    with pytest.raises(ValueError, match="obs_var"):
        predict_keypoints(model, x, SPEC, t=2, method="explicit")
    plain = HourglassNet(HourglassConfig(num_keypoints=3, features=16)).eval()
    with pytest.raises(ValueError, match="logvar"):
        predict_keypoints(plain, x, SPEC, t=2, method="heteroscedastic")
    with pytest.raises(ValueError, match="method"):
        predict_keypoints(model, x, SPEC, method="nope")


def test_uint8_image_is_scaled_to_unit_range(net):
    model, _ = net
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    a = predict_keypoints(model, img, SPEC, t=3)
    b = predict_keypoints(model, torch.from_numpy(img).permute(2, 0, 1).float() / 255.0, SPEC, t=3)
    assert a["keypoints"] == b["keypoints"]
