"""Covariance methods (nn_server.uncertainty.covariance) on maps and samples with known answers."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy import stats

from nn_server import heatmaps as hm
from nn_server.uncertainty import covariance as C


def gaussian_map(sigma_cells: np.ndarray, centre: np.ndarray, size: int = 48) -> np.ndarray:
    """Unnormalised Gaussian exp(-d^T S^-1 d / 2) sampled at cell centres (the heatmap target form)."""
    yy, xx = np.mgrid[0:size, 0:size]
    d = np.stack([xx - centre[0], yy - centre[1]], axis=-1)
    q = np.einsum("...i,ij,...j->...", d, np.linalg.inv(sigma_cells), d)
    return np.exp(-0.5 * q)


def random_sigma(rng: np.random.Generator, sigma: float) -> np.ndarray:
    """Random orientation, minor std `sigma` cells, axis ratio in [1, 1.5]."""
    th = rng.uniform(0, np.pi)
    ratio = rng.uniform(1.0, 1.5)
    r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return r @ np.diag([(sigma * ratio) ** 2, sigma**2]) @ r.T


def relative_errors(estimator, sigma: float, n: int, seed: int) -> np.ndarray:
    """||S_hat - S||_F / ||S||_F over n maps with sub-cell centre offsets, estimated about the true centre."""
    rng = np.random.default_rng(seed)
    errs = []
    for _ in range(n):
        s = random_sigma(rng, sigma)
        c = np.array([24.0, 24.0]) + rng.uniform(-0.5, 0.5, 2)
        est = estimator(gaussian_map(s, c), c)
        errs.append(np.linalg.norm(est - s) / np.linalg.norm(s))
    return np.array(errs)


def test_truncation_factor_matches_numerical_integration():
    # E[x^2 | q <= R] for a unit 2-D Gaussian, integrated on a fine grid, independently of the closed form.
    tau = 0.05
    g = np.linspace(-4, 4, 1601)
    xx, yy = np.meshgrid(g, g)
    dens = np.exp(-0.5 * (xx**2 + yy**2))
    inside = dens >= tau
    c_num = (dens * xx**2 * inside).sum() / (dens * inside).sum()
    assert C.truncation_factor(tau) == pytest.approx(c_num, abs=2e-3)
    assert C.truncation_factor(tau) == pytest.approx(0.8423, abs=1e-4)


def test_binarised_factor_is_uniform_disk_moment():
    # Uniform disk of radius^2 R = -2 ln 0.6: per-axis second moment R/4 = 0.2554.
    g = np.linspace(-2, 2, 2001)
    xx, yy = np.meshgrid(g, g)
    inside = np.exp(-0.5 * (xx**2 + yy**2)) >= 0.6
    assert C.binarised_factor(0.6) == pytest.approx((xx[inside] ** 2).mean(), abs=1e-3)
    assert C.binarised_factor(0.6) == pytest.approx(0.2554, abs=1e-4)


@pytest.mark.parametrize("sigma", [1.5, 2.0, 3.0, 4.0])
def test_moments_recovers_known_sigma(sigma):
    errs = relative_errors(lambda b, c: C.moments_cells(b, c), sigma, 200, seed=int(sigma * 10))
    assert np.median(errs) <= 0.02
    assert np.percentile(errs, 95) <= 0.05


def binarised_moments(b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The paper's uncorrected estimate, computed here: the level set B >= 0.6 max(B), each cell weight 1,
    second moments about c (cells**2)."""
    ii, jj = np.nonzero(b >= 0.6 * b.max())
    d = np.stack([jj - c[0], ii - c[1]], axis=1)
    return d.T @ d / len(d)


def test_moments_paper_corrected_within_15_percent_at_3_cells():
    def est(b, c):
        return C.moments_paper(b, c, stride=1) - C.quantisation_floor(1)

    errs = relative_errors(est, 3.0, 200, seed=3)
    assert np.percentile(errs, 95) <= 0.15
    assert np.median(errs) < 0.1


def test_moments_paper_uncorrected_are_about_4x_too_small_and_the_correction_is_r2_over_4():
    # The uniform disk r**2 <= R, R = -2 ln 0.6, has per-axis second moment R/4 = 0.2554 of the Gaussian's
    # (whitened): the binarised moments are ~1/3.9 of Sigma, and moments_paper divides exactly that factor out.
    factor = -2.0 * math.log(0.6) / 4.0
    rng = np.random.default_rng(3)
    ratio = []
    for _ in range(200):
        s = random_sigma(rng, 3.0)
        c = np.array([24.0, 24.0]) + rng.uniform(-0.5, 0.5, 2)
        b = gaussian_map(s, c)
        raw = binarised_moments(b, c)
        ratio.append(np.trace(raw) / np.trace(s))
        np.testing.assert_allclose(
            C.moments_paper(b, c, stride=1) - np.eye(2) / 12.0, raw / factor, atol=1e-9
        )
    ratio = np.array(ratio)
    assert np.median(ratio) == pytest.approx(factor, rel=0.03)  # measured 0.258 (cell counting)
    assert 0.9 * factor <= np.percentile(ratio, 5) and np.percentile(ratio, 95) <= 1.1 * factor


def test_moments_in_input_pixels_from_rendered_target():
    # A part-1 target of sigma 12 px (3 cells) at stride 4 gives sigma_px^2 I + (s^2/12) I in px^2.
    uv = np.array([[37.3, 29.8]])
    stride, sigma_px = 4, 12.0
    b = hm.render_gaussians(uv, None, (24, 24), stride, sigma_px)[0]
    cov = C.moments(b, hm.image_to_heatmap(uv[0], stride), stride)
    expect = (sigma_px**2 + stride**2 / 12.0) * np.eye(2)
    assert np.linalg.norm(cov - expect) / np.linalg.norm(expect) < 0.03


def test_moments_use_only_the_component_holding_the_location():
    s = np.diag([4.0, 4.0])
    one = gaussian_map(s, np.array([12.0, 12.0]))
    two = one + gaussian_map(np.diag([9.0, 9.0]), np.array([36.0, 36.0]))
    c = np.array([12.0, 12.0])
    np.testing.assert_allclose(C.moments_cells(two, c), C.moments_cells(one, c), atol=1e-9)


def test_moments_of_zero_map_is_none():
    assert C.moments(np.zeros((8, 8)), np.array([3.0, 3.0]), 4) is None


def test_explicit_is_sample_covariance_plus_observation_noise():
    y = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [2.0, 2.0]])
    # mean (1, 1); deviations +-1 on each axis, uncorrelated: 1/t normalisation gives variance 1.
    np.testing.assert_allclose(C.explicit(y, 0.25), [[1.25, 0.0], [0.0, 1.25]])
    np.testing.assert_allclose(C.sample_covariance(y), np.cov(y.T, bias=True))


def test_heteroscedastic_adds_mean_predicted_variance():
    y = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [2.0, 2.0]])
    np.testing.assert_allclose(C.heteroscedastic(y, [0.5, 1.5, 1.0, 1.0]), [[2.0, 0.0], [0.0, 2.0]])


def test_identical_samples_have_zero_sample_covariance():
    y = np.tile([[5.5, 7.25]], (20, 1))
    assert np.all(C.sample_covariance(y) == 0.0)


def blob(shape, centre, sigma):
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    return np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * sigma**2))


def centroid(img):
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    return np.array([(img * xx).sum(), (img * yy).sum()]) / img.sum()


@pytest.mark.parametrize("scale", [2.0, 0.5, 1.0])
def test_to_image_frame_follows_the_image_content_through_crop_and_resize(scale):
    # A blob at a known sub-pixel image location; crop a box, resize it with OpenCV (pixel-centre convention),
    # find the blob in the crop, map back: within 0.05 px of the truth.
    true = np.array([61.3, 47.8])
    img = blob((120, 140), true, 5.0).astype(np.float32)
    x0, y0, w, h = 30, 20, 64, 56
    crop = cv2.resize(
        img[y0 : y0 + h, x0 : x0 + w], (int(w * scale), int(h * scale)), interpolation=cv2.INTER_LINEAR
    )
    uv_img, _ = C.to_image_frame(centroid(crop), np.eye(2), scale, (x0, y0))
    assert np.abs(uv_img - true).max() < 0.05


def test_to_image_frame_covariance_is_that_of_mapped_samples():
    # Push samples through the uv map; their covariance must equal the mapped covariance (exact for an affine map).
    rng = np.random.default_rng(0)
    pts = rng.multivariate_normal([40, 30], [[9.0, 2.0], [2.0, 4.0]], size=500)
    cov_crop = np.cov(pts.T)
    scale, offset = (2.5, 1.25), (100.0, 7.0)
    mapped, _ = C.to_image_frame(pts, np.zeros((500, 2, 2)), scale, offset)
    _, cov_img = C.to_image_frame(pts.mean(0), cov_crop, scale, offset)
    np.testing.assert_allclose(cov_img, np.cov(mapped.T), rtol=1e-12)
    # Isotropic scale s: Sigma / s^2.
    np.testing.assert_allclose(C.to_image_frame(pts[0], cov_crop, 4.0, (0, 0))[1], cov_crop / 16.0)


def test_to_crop_frame_inverts_to_image_frame():
    uv, cov = np.array([[3.0, 4.0], [10.5, 0.0]]), np.array([[[2.0, 0.3], [0.3, 1.0]]] * 2)
    back = C.to_crop_frame(*C.to_image_frame(uv, cov, (2.0, 3.0), (5.0, 6.0)), (2.0, 3.0), (5.0, 6.0))
    np.testing.assert_allclose(back[0], uv, atol=1e-12)
    np.testing.assert_allclose(back[1], cov)


def test_ideal_coverage_is_chi2_two_dof():
    # Used by calibration; stated here beside the other closed forms.
    for s in (0.5, 1.0, 2.0):
        assert 1 - math.exp(-s * s / 2) == pytest.approx(stats.chi2.cdf(s * s, 2))
