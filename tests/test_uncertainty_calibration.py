"""Covariance calibration (nn_server.uncertainty.calibration): the fit, and coverage on a second held-out split."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from torch import nn

from nn_server import heatmaps as hm
from nn_server.nets.common import MCDropout
from nn_server.uncertainty.calibration import (
    Calibration,
    calibrate_trainer,
    coverage,
    fit_calibration,
    fit_from_errors,
    fit_scale,
    ideal_coverage,
    mahalanobis_sq,
    observation_variance,
)
from nn_server.uncertainty.predict import raw_covariances, run_passes

torch.set_num_threads(1)


def random_covs(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.standard_normal((n, 2, 2))
    return a @ a.transpose(0, 2, 1) + 0.1 * np.eye(2)


def gaussian_errors(rng: np.random.Generator, covs: np.ndarray) -> np.ndarray:
    return np.einsum("nij,nj->ni", np.linalg.cholesky(covs), rng.standard_normal((covs.shape[0], 2)))


def test_mahalanobis_matches_linear_solve():
    rng = np.random.default_rng(0)
    covs = random_covs(rng, 50)
    e = rng.standard_normal((50, 2))
    ref = np.array([e[i] @ np.linalg.solve(covs[i], e[i]) for i in range(50)])
    np.testing.assert_allclose(mahalanobis_sq(e, covs), ref, rtol=1e-10)


def test_scale_recovers_a_known_overconfidence():
    # True covariances, reported 5x too small: the fit returns ~5 and the whole calibrated curve is the ideal one.
    rng = np.random.default_rng(1)
    covs = random_covs(rng, 20000)
    e = gaussian_errors(rng, covs)
    d2 = mahalanobis_sq(e, covs / 5.0)
    k = fit_scale(d2)
    assert k == pytest.approx(5.0, rel=0.05)
    s = np.array([0.5, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(coverage(d2, s, k), ideal_coverage(s), atol=0.02)
    # Exact at s = 1 on the fitting set, to 1/N.
    assert abs(coverage(d2, 1.0, k)[0] - ideal_coverage(1.0)) <= 1.0 / d2.size


def test_scale_is_robust_to_gross_outliers():
    rng = np.random.default_rng(2)
    covs = random_covs(rng, 5000)
    e = gaussian_errors(rng, covs)
    e_bad = e.copy()
    e_bad[:250] *= 100.0  # 5 % decoded on the wrong blob
    k, k_bad = fit_scale(mahalanobis_sq(e, covs)), fit_scale(mahalanobis_sq(e_bad, covs))
    assert k_bad / k < 1.12  # a moment fit (mean d^2 / 2) would grow ~500x


def test_observation_variance_is_per_axis_mean_square():
    assert observation_variance(np.array([[1.0, 2.0], [3.0, 0.0]])) == pytest.approx((1 + 4 + 9 + 0) / 4)


def test_calibration_survives_a_weights_only_checkpoint():
    rng = np.random.default_rng(3)
    covs = random_covs(rng, 300)
    cal = fit_from_errors(
        gaussian_errors(rng, covs), {"moments": covs, "explicit": covs * 2}, obs_var_px2=0.5, t=20
    )
    buf = io.BytesIO()
    torch.save({"calibration": cal.to_dict()}, buf)
    buf.seek(0)
    back = Calibration.from_dict(torch.load(buf, weights_only=True)["calibration"])
    assert back.scales == cal.scales and back.obs_var_px2 == 0.5 and back.t == 20
    assert Calibration.from_dict({"moments": 2.0}).scales == {"moments": 2.0}
    with pytest.raises(ValueError):
        Calibration.from_dict({"moments": -1.0})


# --- end to end: a small trained heatmap network, MC predictions on two held-out splits ---------------------

SIZE, STRIDE, SIGMA_PX = 32, 2, 2.0


class TinyHeatmapNet(nn.Module):
    """Conv trunk to stride 2, MCDropout, conv head to one heatmap; the part-1 prefix/suffix contract."""

    def __init__(self) -> None:
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Conv2d(3, 16, 3, padding=1),
            nn.BatchNorm2d(16),
            nn.ReLU(),
            nn.AvgPool2d(2),
            nn.Conv2d(16, 16, 3, padding=1),
            nn.ReLU(),
        )
        self.dropout = MCDropout(0.1)
        self.head = nn.Sequential(nn.Conv2d(16, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 1, 3, padding=1))

    def forward_prefix(self, x):
        return {"f": self.trunk(x)}

    def forward_suffix(self, state):
        return {"heatmaps": [self.head(self.dropout(state["f"]))]}

    def forward(self, x):
        return self.forward_suffix(self.forward_prefix(x))


def blob_frames(n: int, rng: np.random.Generator):
    """Noisy images of a blob at a random sub-pixel location (noise level varies per image)."""
    uv = rng.uniform(6, SIZE - 7, (n, 1, 2))
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    img = np.exp(-((xx - uv[:, 0, 0, None, None]) ** 2 + (yy - uv[:, 0, 1, None, None]) ** 2) / (2 * 1.5**2))
    img = img + rng.uniform(0.05, 0.4, (n, 1, 1)) * rng.standard_normal(img.shape)
    x = torch.from_numpy(np.repeat(img[:, None], 3, axis=1)).float()
    return x, uv


@pytest.fixture(scope="module")
def trained_net():
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    model = TinyHeatmapNet()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    size_hw = (SIZE // STRIDE, SIZE // STRIDE)
    for _ in range(200):
        x, uv = blob_frames(32, rng)
        target = torch.from_numpy(
            np.stack([hm.render_gaussians(u, None, size_hw, STRIDE, SIGMA_PX) for u in uv])
        )
        loss = ((model(x)["heatmaps"][-1] - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return model


def split(n: int, seed: int):
    x, uv = blob_frames(n, np.random.default_rng(seed))
    return [(x[i : i + 1], uv[i], np.ones(1, dtype=bool)) for i in range(n)]


def test_calibrated_coverage_holds_on_another_split(trained_net):
    spec = hm.HeatmapSpec(stride=STRIDE, sigma_px=SIGMA_PX)
    cal = fit_calibration(trained_net, split(400, seed=1), spec, t=20, seed=0, chunk=20)
    assert set(cal.scales) == {"moments", "moments_paper", "explicit"}  # no logvar head
    held = split(400, seed=2)
    arrays = [run_passes(trained_net, x, spec, 20, 10_000 + i, chunk=20) for i, (x, _, _) in enumerate(held)]
    err = np.concatenate([a.uv - uv for a, (_, uv, _) in zip(arrays, held)])
    assert np.sqrt(np.mean(err**2)) < 0.6  # the network works (px RMS per axis)
    for method, k in cal.scales.items():
        covs = np.concatenate([raw_covariances(a, method, cal.obs_var_px2) for a in arrays])
        d2 = mahalanobis_sq(err, covs)
        assert abs(coverage(d2, 1.0, k)[0] - ideal_coverage(1.0)) <= 0.05, method
        # ...and calibration mattered: uncalibrated coverage is off by more than that.
        assert abs(coverage(d2, 1.0)[0] - ideal_coverage(1.0)) > 0.05, method


def test_calibrate_trainer_stores_what_predict_applies():
    from nn_server.trainer import InputConfig, Sample, TrainConfig, Trainer
    from nn_server.uncertainty.predict import predict_keypoints

    torch.manual_seed(0)
    tr = Trainer(
        {"name": "hourglass", "num_keypoints": 2, "features": 16, "logvar_head": True},
        InputConfig(height=64, width=64),
        train_cfg=TrainConfig(augment=False, bf16="off", channels_last="off"),
    )
    rng = np.random.default_rng(0)
    # Keypoint 1 of the first frame is self-occluded (vis 2): it must not count.
    samples = [
        Sample(
            rng.integers(0, 256, (96, 128, 3), dtype=np.uint8), rng.uniform(10, 80, (2, 2)), np.array([3, 3])
        )
        for _ in range(8)
    ]
    samples[0].vis = np.array([3, 2])
    cal = calibrate_trainer(tr, samples, t=4)
    assert cal.n_keypoints == 15
    assert set(tr.calibration["scales"]) == {"moments", "moments_paper", "explicit", "heteroscedastic"}
    x = tr.input_tensor([tr.prepare(samples[0], train=False)])
    on = predict_keypoints(tr.model, x, tr.heatmap, t=4, method="explicit", calibration=tr.calibration)
    off = predict_keypoints(
        tr.model, x, tr.heatmap, t=4, method="explicit", calibration=tr.calibration, apply_calibration=False
    )
    k = tr.calibration["scales"]["explicit"]
    np.testing.assert_allclose(on["keypoints"][0]["cov"], k * np.array(off["keypoints"][0]["cov"]))
