"""PnP on synthetic correspondences: every method, RANSAC, minimum counts, weighted refinement and cov6."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from keyloc.convert.pnp import METHODS, PnPError, min_keypoints, select_keypoints, solve_pnp
from keyloc.convert.refine import nees, pose_covariance, pose_delta, project_with_jacobian, so3_exp

K = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])


def scene(n: int, seed: int, coplanar: bool = False):
    """n model points in a 10 cm cube (z = 0 if coplanar), a random pose 0.4–0.7 m away, exact projections."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-0.05, 0.05, (n, 3))
    if coplanar:
        X[:, 2] = 0.0
    R = so3_exp(rng.normal(size=3) * 0.6)
    t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0.4, 0.7)])
    uv, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, None)
    return X, uv.reshape(-1, 2), R, t


def errors(res, R, t):
    d = pose_delta(res.R, res.t, R, t)
    return np.degrees(np.linalg.norm(d[:3])), np.linalg.norm(d[3:])


# (method, n, coplanar): every method on a configuration it is meant for
CASES = [
    ("epnp_iterative", 12, False),
    ("iterative", 12, False),
    ("iterative", 12, True),
    ("epnp", 12, False),
    ("sqpnp", 12, False),
    ("sqpnp", 12, True),
    ("p3p", 4, False),
    ("ap3p", 4, False),
    ("ippe", 12, True),
    ("dls", 12, False),
    ("upnp", 12, False),
]


@pytest.mark.parametrize("method,n,coplanar", CASES)
def test_every_method_recovers_the_exact_pose_from_exact_points(method, n, coplanar):
    # tolerance: 1e-4 degrees and 1 micrometre at 0.4-0.7 m (double-precision solvers on exact data)
    for seed in range(5):
        X, uv, R, t = scene(n, seed, coplanar)
        res = solve_pnp(X, uv, K, method=method)
        assert res.success
        rot, tr = errors(res, R, t)
        assert rot < 1e-4 and tr < 1e-6, (method, seed, rot, tr)
        assert res.reproj_err_px < 1e-4


@pytest.mark.parametrize("method,n,coplanar", [c for c in CASES if c[1] > 4])
def test_every_method_recovers_the_pose_under_half_a_pixel_of_noise(method, n, coplanar):
    # tolerance: 3 degrees and 1 cm at 0.4-0.7 m, with sigma = 0.5 px on 12 points of a 10 cm object (~100 px
    # across). Measured worst over these seeds: 1.1 deg / 5 mm non-coplanar, 2.5 deg / 8 mm coplanar.
    for seed in range(5):
        X, uv, R, t = scene(n, 100 + seed, coplanar)
        uv = uv + np.random.default_rng(seed).normal(0.0, 0.5, uv.shape)
        res = solve_pnp(X, uv, K, method=method)
        rot, tr = errors(res, R, t)
        assert rot < 3.0 and tr < 1e-2, (method, seed, rot, tr)


@pytest.mark.parametrize("method", ["epnp_iterative", "iterative", "epnp", "sqpnp", "p3p", "ap3p"])
def test_ransac_recovers_the_pose_with_30_percent_outliers(method):
    for seed in range(3):
        X, uv, R, t = scene(20, 200 + seed)
        rng = np.random.default_rng(seed)
        uv = uv + rng.normal(0.0, 0.5, uv.shape)
        bad = rng.choice(20, 6, replace=False)
        # outliers 30-100 px off in random directions, far beyond the 8 px inlier threshold
        ang = rng.uniform(0, 2 * np.pi, 6)
        uv[bad] += rng.uniform(30, 100, (6, 1)) * np.stack([np.cos(ang), np.sin(ang)], 1)
        plain = solve_pnp(X, uv, K, method="epnp_iterative")
        assert errors(plain, R, t)[0] > 1.0  # the outliers do break a plain solve
        res = solve_pnp(X, uv, K, method=method, ransac=True, ransac_px=8.0)
        assert res.success and res.method.startswith("ransac+")
        rot, tr = errors(res, R, t)
        assert rot < 1.0 and tr < 5e-3, (method, seed, rot, tr)
        assert set(res.inliers.tolist()) == set(range(20)) - set(bad.tolist())


# (method, ransac, coplanar, n below the minimum, the minimum measured on OpenCV 5.1)
BELOW = [
    ("epnp_iterative", False, False, 3, 4),
    ("iterative", False, False, 5, 6),
    ("iterative", False, True, 3, 4),
    ("epnp", False, False, 3, 4),
    ("sqpnp", False, False, 2, 3),
    ("p3p", False, False, 3, 4),
    ("ap3p", False, False, 3, 4),
    ("ippe", False, True, 3, 4),
    ("dls", False, False, 3, 4),
    ("upnp", False, False, 3, 4),
    ("epnp_iterative", True, False, 3, 4),
    ("iterative", True, False, 3, 4),
    ("sqpnp", True, False, 3, 4),
    ("p3p", True, False, 3, 4),
]


@pytest.mark.parametrize("method,ransac,coplanar,n,need", BELOW)
def test_below_the_minimum_count_is_not_enough_keypoints(method, ransac, coplanar, n, need):
    X, uv, _, _ = scene(n, 7, coplanar)
    with pytest.raises(PnPError) as e:
        solve_pnp(X, uv, K, method=method, ransac=ransac)
    assert e.value.code == "not_enough_keypoints"
    assert e.value.field == "uv"
    assert e.value.extra["needed"] == need and e.value.extra["got"] == n


@pytest.mark.parametrize("method,ransac,coplanar,n,need", BELOW)
def test_at_the_minimum_count_the_solver_runs(method, ransac, coplanar, n, need):
    assert min_keypoints(method, coplanar=coplanar, ransac=ransac) == need
    X, uv, _, _ = scene(need, 8, coplanar)
    assert solve_pnp(X, uv, K, method=method, ransac=ransac).success


def test_the_minimum_table_is_what_opencv_itself_accepts():
    X, uv, _, _ = scene(5, 9)
    with pytest.raises(cv2.error):  # ITERATIVE without a guess: 6 non-coplanar points
        cv2.solvePnP(X, uv, K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    Xc, uvc, _, _ = scene(4, 9, coplanar=True)
    assert cv2.solvePnP(Xc, uvc, K, None, flags=cv2.SOLVEPNP_ITERATIVE)[0]
    with pytest.raises(cv2.error):  # EPnP: 4
        cv2.solvePnP(X[:3], uv[:3], K, None, flags=cv2.SOLVEPNP_EPNP)
    assert cv2.solvePnP(X[:3], uv[:3], K, None, flags=cv2.SOLVEPNP_SQPNP)[0]  # SQPnP: 3
    with pytest.raises(cv2.error):  # P3P: exactly 4
        cv2.solvePnP(X, uv, K, None, flags=cv2.SOLVEPNP_P3P)
    assert not hasattr(cv2, "SOLVEPNP_DLS") and not hasattr(cv2, "SOLVEPNP_UPNP")


def test_with_four_points_epnp_is_inaccurate_and_p3p_is_exact():
    # measured over 200 exact 4-point scenes: within 1e-3 deg in 13 (epnp), 191 (epnp_iterative),
    # 192 (sqpnp), 200 (p3p, ap3p). Here: 50 scenes.
    exact = {m: 0 for m in ("epnp", "epnp_iterative", "sqpnp", "p3p", "ap3p")}
    for seed in range(50):
        X, uv, R, t = scene(4, 300 + seed)
        for m in exact:
            exact[m] += errors(solve_pnp(X, uv, K, method=m), R, t)[0] < 1e-3
    assert exact["epnp"] <= 10, exact
    assert exact["p3p"] == exact["ap3p"] == 50, exact
    assert exact["epnp_iterative"] >= 45 and exact["sqpnp"] >= 45, exact


def test_epnp_is_unreliable_on_coplanar_points_where_sqpnp_ippe_and_iterative_are_not():
    # measured over 200 exact coplanar scenes: EPnP and DREAM's EPnP+ITERATIVE land > 10 deg off in 41-42
    # of them; SQPnP, IPPE and ITERATIVE (homography start) in none. Here: 40 scenes.
    wrong = {m: 0 for m in ("epnp", "epnp_iterative", "sqpnp", "ippe", "iterative")}
    for seed in range(40):
        X, uv, R, t = scene(12, 100 + seed, coplanar=True)
        for m in wrong:
            wrong[m] += errors(solve_pnp(X, uv, K, method=m), R, t)[0] > 10.0
    assert wrong["epnp"] >= 4 and wrong["epnp_iterative"] >= 4, wrong
    assert wrong["sqpnp"] == wrong["ippe"] == wrong["iterative"] == 0, wrong


@pytest.mark.parametrize("alias", ["dls", "upnp"])
def test_dls_and_upnp_say_that_they_run_epnp(alias):
    X, uv, _, _ = scene(10, 11)
    uv = uv + np.random.default_rng(0).normal(0, 1.0, uv.shape)
    res = solve_pnp(X, uv, K, method=alias)
    ref = solve_pnp(X, uv, K, method="epnp")
    assert res.method == "epnp" and res.requested == alias
    assert "ran EPnP" in res.notes[0]
    np.testing.assert_array_equal(res.R, ref.R)
    np.testing.assert_array_equal(res.t, ref.t)


def test_wrong_method_configurations_are_bad_requests():
    X, uv, _, _ = scene(8, 12)
    for kwargs, fieldname in [
        ({"method": "p3p"}, "method"),  # 8 points without RANSAC
        ({"method": "ippe"}, "method"),  # not coplanar
        ({"method": "dlt"}, "method"),
        ({"refine": "weighted"}, "cov"),  # no covariances
        ({"refine": "gn"}, "refine"),
        ({"cov": -np.tile(np.eye(2), (8, 1, 1))}, "cov"),
    ]:
        with pytest.raises(PnPError) as e:
            solve_pnp(X, uv, K, **kwargs)
        assert e.value.code == "bad_request" and e.value.field == fieldname, kwargs


def test_refine_lm_lowers_the_reprojection_error_of_epnp():
    X, uv, _, _ = scene(12, 13)
    uv = uv + np.random.default_rng(1).normal(0, 2.0, uv.shape)
    epnp = solve_pnp(X, uv, K, method="epnp")
    lm = solve_pnp(X, uv, K, method="epnp", refine="lm")
    assert lm.method == "epnp+lm"
    assert np.sum(lm.residuals_px**2) < np.sum(epnp.residuals_px**2) - 1e-6


def test_distortion_is_modelled_by_every_stage():
    dist = np.array([-0.25, 0.08, 0.001, -0.0005, 0.0])
    X, _, R, t = scene(15, 14)
    uv, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, dist)
    uv = uv.reshape(-1, 2)
    cov = np.tile(np.eye(2) * 0.25, (15, 1, 1))
    for refine in (None, "lm", "weighted"):
        res = solve_pnp(X, uv, K, dist=dist, refine=refine, cov=cov)
        rot, tr = errors(res, R, t)
        assert rot < 1e-5 and tr < 1e-7, (refine, rot, tr)


def test_projection_jacobian_matches_finite_differences_of_the_left_perturbation():
    dist = np.array([-0.2, 0.05, 0.001, 0.002, 0.01])
    X, _, R, t = scene(6, 15)
    _, J = project_with_jacobian(X, R, t, K, dist)
    h = 1e-7
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        up, _ = project_with_jacobian(X, so3_exp(d[:3]) @ R, t + d[3:], K, dist)
        dn, _ = project_with_jacobian(X, so3_exp(-d[:3]) @ R, t - d[3:], K, dist)
        np.testing.assert_allclose(J[:, :, k], (up - dn) / (2 * h), rtol=1e-5, atol=1e-3)


def test_select_keypoints_drops_low_scores_off_image_nan_and_invisible():
    # the image spans [-0.5, 639.5) x [-0.5, 479.5) (keyloc.pixels.on_image): 639.5 is the far edge, off it
    uv = np.array(
        [[10, 10], [-0.6, 5], [639.49, 479.49], [639.5, 5], [np.nan, 3], [50, 60], [70, 80], [-0.5, -0.5]]
    )
    scores = np.array([0.9, 0.9, 0.9, 0.9, 0.9, 0.05, 0.9, 0.9])
    visible = np.array([1, 1, 1, 1, 1, 1, 0, 1], bool)
    keep = select_keypoints(uv, scores, min_score=0.1, image_size=(640, 480), visible=visible)
    assert keep.tolist() == [0, 2, 7]


def _anisotropic_trial(seed: int, sigma_major: float = 2.0, ratio: float = 5.0):
    """10-20 points; per-point covariances with axis ratio 5 (std devs) in random orientations; noise drawn
    from them."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(10, 21))
    X, uv, R, t = scene(n, 10_000 + seed)
    ang = rng.uniform(0, np.pi, n)
    c, s = np.cos(ang), np.sin(ang)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    cov = rot @ np.diag([sigma_major**2, (sigma_major / ratio) ** 2]) @ np.transpose(rot, (0, 2, 1))
    uv = uv + np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(n, 2)))
    return X, uv, cov, R, t


def test_weighted_refinement_beats_lm_and_its_cov6_is_consistent():
    lm_err, w_err, nees_w, nees_lm = [], [], [], []
    for seed in range(200):
        X, uv, cov, R, t = _anisotropic_trial(seed)
        lm = solve_pnp(X, uv, K, refine="lm", cov=cov)
        w = solve_pnp(X, uv, K, refine="weighted", cov=cov)
        assert w.method == "epnp_iterative+weighted"
        lm_err.append(errors(lm, R, t))
        w_err.append(errors(w, R, t))
        nees_w.append(nees(w.R, w.t, R, t, w.cov6))
        nees_lm.append(nees(lm.R, lm.t, R, t, lm.cov6))
    ratio = np.median(w_err, axis=0) / np.median(lm_err, axis=0)
    # measured: 0.43 (rotation), 0.42 (translation)
    assert ratio[0] <= 0.85 and ratio[1] <= 0.85, ratio
    # mean of 200 chi2_6 draws: 6 +- 0.25 (1 sigma); measured 5.97
    assert abs(np.mean(nees_w) - 6.0) <= 0.6, np.mean(nees_w)
    # the sandwich covariance of plain LM is consistent too (measured 5.70)
    assert abs(np.mean(nees_lm) - 6.0) <= 0.6, np.mean(nees_lm)


def test_cov6_without_keypoint_covariances_scales_with_the_residuals():
    X, uv0, R, t = scene(15, 16)
    noise = np.random.default_rng(2).normal(0, 1.0, uv0.shape)
    c1 = solve_pnp(X, uv0 + noise, K).cov6
    c2 = solve_pnp(X, uv0 + 3 * noise, K).cov6
    # sigma^2 from the residuals: 3x the noise gives ~9x the covariance (the pose moves a little)
    np.testing.assert_allclose(np.diag(c2) / np.diag(c1), 9.0, rtol=0.1)
    assert pose_covariance(X[:3], uv0[:3], K, R, t) is None  # 2N - 6 = 0 degrees of freedom


def test_methods_list_is_what_the_docs_table_names():
    assert set(METHODS) == {
        "epnp_iterative",
        "iterative",
        "epnp",
        "sqpnp",
        "p3p",
        "ap3p",
        "ippe",
        "dls",
        "upnp",
    }
