"""Keypoint metrics: precision@s against its ideal curves, DREAM's AUCs, PCK, OKS, AP and RPErr."""

from __future__ import annotations

import math

import numpy as np
import pytest

from keyloc.convert.symmetry import rotation_about_axis
from keyloc.score import keypoint_error as ke

W, H = 640, 480
K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
COV = np.array([[9.0, 3.0], [3.0, 4.0]])  # a known anisotropic predicted covariance, px²


def gaussian_predictions(n, cov_true, seed):
    rng = np.random.default_rng(seed)
    uv_gt = rng.uniform([20, 20], [W - 20, H - 20], (n, 2))
    uv_pred = uv_gt + rng.multivariate_normal([0, 0], cov_true, n)
    return uv_pred, uv_gt


def test_ideal_curves_have_the_documented_values():
    np.testing.assert_allclose(
        ke.ideal_precision_chi2([0.5, 1, 2, 3]), [0.118, 0.393, 0.865, 0.989], atol=5e-4
    )
    np.testing.assert_allclose(ke.ideal_precision_erf([1, 2, 3]), [0.6827, 0.9545, 0.9973], atol=5e-5)
    # the erf variant's radius covers erf(s/√2) of a 2-D Gaussian: P(χ²₂ ≤ r²) = 1 − exp(−r²/2)
    s = ke.PRECISION_S
    np.testing.assert_allclose(
        ke.ideal_precision_chi2(ke.erf_radius(s)), ke.ideal_precision_erf(s), atol=1e-12
    )


@pytest.mark.parametrize("variant", ["chi2", "erf"])
def test_precision_at_s_of_calibrated_gaussian_samples_follows_the_ideal_curve(variant):
    uv_pred, uv_gt = gaussian_predictions(20_000, COV, seed=1)
    cov = np.broadcast_to(COV, (20_000, 2, 2))
    got = ke.precision_at_s(uv_pred, cov, uv_gt, W, H, variant=variant)
    ideal = (
        ke.ideal_precision_chi2(ke.PRECISION_S)
        if variant == "chi2"
        else ke.ideal_precision_erf(ke.PRECISION_S)
    )
    assert np.abs(got - ideal).max() <= 0.01  # within 1 point at every s = 0.25..3


def test_precision_at_s_of_a_gaussian_twice_as_wide_falls_clearly_below():
    uv_pred, uv_gt = gaussian_predictions(100, 4.0 * COV, seed=2)  # σ twice the predicted one
    cov = np.broadcast_to(COV, (100, 2, 2))
    got = ke.precision_at_s(uv_pred, cov, uv_gt, W, H, s_values=[1.0])
    assert got[0] < 0.2  # ideal 0.393; a 2x-too-confident predictor gets 1 − exp(−1/8) = 0.118 on average


def test_mahalanobis_distance_of_a_known_error():
    # e = (3, 0) against Σ = diag(9, 4): √(9/9) = 1; a miss is infinite
    d = ke.mahalanobis(
        [[13.0, 10.0], [np.nan, np.nan]], [np.diag([9.0, 4.0])] * 2, [[10.0, 10.0], [1.0, 1.0]]
    )
    assert d[0] == pytest.approx(1.0) and d[1] == math.inf


def test_dream_pck_auc_of_a_perfect_detector_is_0_99925():
    """Not 1.0: DREAM counts errors strictly below each threshold, so at threshold 0 a perfect detector counts
    0, and trapz over the first 0.01 px step gives half an interval: (20 − 0.005) / 20 = 0.99925."""
    uv_gt = np.random.default_rng(3).uniform([0, 0], [W, H], (500, 2))
    out = ke.dream_pck_auc(uv_gt.copy(), uv_gt, W, H)
    assert out["l2_error_auc"] == pytest.approx(0.99925, abs=1e-12)


def test_dream_pck_auc_counts_misses_and_ignores_out_of_frame_keypoints():
    uv_gt = np.array([[10.0, 10.0], [100.0, 50.0], [700.0, 10.0], [20.0, 30.0]])  # the third is out of frame
    uv_pred = uv_gt + [[5.005, 0.0], [0.0, 5.005], [0.0, 0.0], [np.nan, np.nan]]  # the last one is missed
    out = ke.dream_pck_auc(uv_pred, uv_gt, W, H)
    assert (
        out["num_gt_inframe"] == 3
        and out["num_missing_gt_inframe"] == 1
        and out["num_found_gt_outframe"] == 1
    )
    # two of three found with error 5.005: counted from threshold 5.01 on (1499 samples, half a step at the jump)
    assert out["l2_error_auc"] == pytest.approx((2 / 3) * (1499 - 0.5) * 0.01 / 20, abs=1e-12)


def test_dream_add_auc_of_a_perfect_estimator_is_0_9999():
    """Not 1.0: trapz over arange(0, 0.1, 1e-5) (10^4 samples) spans 0.1 − 1e-5, so AUC = 0.09999 / 0.1."""
    out = ke.dream_add_auc(np.zeros(50), np.full(50, 8))
    assert out["add_auc"] == pytest.approx(0.9999, abs=1e-12)


def test_dream_add_auc_counts_pnp_failures_as_misses():
    add = np.array([0.0, 0.0, np.nan, -999.99])  # two failures, one in each of DREAM's conventions
    out = ke.dream_add_auc(add, np.array([8, 8, 8, 8]))
    assert out["num_pnp_found"] == 2 and out["num_pnp_possible"] == 4
    assert out["add_auc"] == pytest.approx(0.9999 / 2, abs=1e-12)
    # frames with fewer than 4 strictly in-frame GT keypoints leave the denominator
    assert ke.dream_add_auc(add, np.array([8, 8, 3, 3]))["add_auc"] == pytest.approx(0.9999, abs=1e-12)


def test_pck_bbox_uses_a_twentieth_of_the_box_diagonal_and_reports_visible_only_beside_it():
    bbox = np.array([[100, 100, 60, 80]])  # diagonal 100 px -> threshold 5 px
    uv_gt = np.array([[[110.0, 110.0], [120.0, 120.0], [130.0, 130.0], [140.0, 140.0], [-5.0, 10.0]]])
    err = np.array([[[4.9, 0.0], [0.0, 5.1], [3.0, 4.0], [np.nan, np.nan], [0.0, 0.0]]])
    vis = np.array([[3, 3, 1, 3, 0]])  # third occluded, fifth out of frame
    out = ke.pck_bbox(uv_gt + err, uv_gt, bbox, W, H, vis=vis)
    assert out["threshold_px"] == [5.0]
    assert out["n_inframe"] == 4 and out["pck"] == pytest.approx(
        2 / 4
    )  # 4.9 and 5.0 pass, 5.1 and the miss fail
    assert out["n_visible"] == 3 and out["pck_visible"] == pytest.approx(1 / 3)


def test_pck_at_c_counts_within_c_pixels_with_misses_as_failures():
    uv_gt = np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [40.0, 40.0]])
    uv_pred = uv_gt + [[0.0, 0.0], [3.0, 4.0], [0.0, 12.5], [np.nan, np.nan]]
    got = ke.pck_at_thresholds(uv_pred, uv_gt, W, H)
    assert len(got) == 21
    assert got[0] == 0.25 and got[4] == 0.25 and got[5] == 0.5 and got[12] == 0.5 and got[13] == 0.75
    assert got[20] == 0.75


def test_oks_follows_cocos_definition():
    uv_gt = np.array([[100.0, 100.0], [200.0, 100.0], [150.0, 180.0]])
    uv_pred = uv_gt + [[3.0, 4.0], [0.0, 0.0], [np.nan, np.nan]]
    area = 2500.0
    labelled = np.array([True, True, True])
    expected = (math.exp(-25.0 / (2 * area * 0.1**2)) + 1.0 + 0.0) / 3
    assert ke.oks(uv_pred, uv_gt, area, labelled) == pytest.approx(expected, rel=1e-12)
    assert ke.oks(uv_gt, uv_gt, area, labelled) == pytest.approx(1.0)
    assert math.isnan(ke.oks(uv_gt, uv_gt, area, np.zeros(3, bool)))


def test_average_precision_uses_cocos_101_point_interpolation():
    # ranked TP, FP, TP of 3 positives: precision 1, 1/2, 2/3 -> interpolated 1, 2/3, 2/3 at recall 1/3, 1/3, 2/3;
    # recall thresholds 0..0.33 (34 of them) read 1, 0.34..0.66 (33) read 2/3, 0.67..1 read 0
    ap = ke.average_precision_101([0.9, 0.8, 0.7], [True, False, True], 3)
    assert ap == pytest.approx((34 * 1.0 + 33 * 2 / 3) / 101, abs=1e-12)
    # AP@0.5: metric >= 0.5 is a TP; a frame without a result (NaN) is a missed positive
    assert ke.ap_at([0.9, 0.2, 0.6, np.nan], [0.9, 0.8, 0.7, 0.1]) == pytest.approx(
        ke.average_precision_101([0.9, 0.8, 0.7], [True, False, True], 4), abs=1e-15
    )
    assert ke.ap_at([1.0, 1.0], [0.5, 0.4]) == pytest.approx(1.0)


def test_rperr_is_zero_at_the_gt_pose_and_the_pixel_shift_of_a_fronto_parallel_move():
    kp3d = np.random.default_rng(4).uniform(-0.05, 0.05, (8, 3)) * [1, 1, 0]
    R, t = rotation_about_axis(0.0, [0, 0, 1]), np.array([0.0, 0.0, 0.5])
    uv_gt = (kp3d + t) @ K.T
    uv_gt = uv_gt[:, :2] / uv_gt[:, 2:]
    assert ke.rperr(R, t, K, kp3d, uv_gt) == pytest.approx(0.0, abs=1e-9)
    assert ke.rperr(R, t + [0.002, 0, 0], K, kp3d, uv_gt) == pytest.approx(600 * 0.002 / 0.5)
    mask = np.zeros(8, bool)
    mask[:3] = True
    assert ke.rperr(R, t + [0.002, 0, 0], K, kp3d, uv_gt, mask) == pytest.approx(2.4)


def test_dream_add_over_keypoints_uses_only_the_pnp_keypoints():
    kp3d = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]])
    R = np.eye(3)
    t = np.array([0.0, 0, 1])
    used = np.array([True, False, True])
    assert ke.add_keypoints(R, t + [0.003, 0.004, 0], R, t, kp3d, used) == pytest.approx(0.005)
