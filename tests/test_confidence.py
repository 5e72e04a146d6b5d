"""The pose confidence (keyloc/convert/confidence.py): the χ² of a known residual by hand, uniform p-values
under the Gaussian model (and not with the wrong dof or without the inverse covariance), keypoints that do not
fit one pose are flagged, a fitted threshold holds its false-alarm rate on fresh draws, the ROC by hand, bad
parameters name their field, and the predict result over the real sockets carries the stored confidence."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import ndtr
from scipy.stats import chi2 as chi2_dist
from scipy.stats import kstest, norm

from keyloc.convert import confidence as C
from keyloc.convert.refine import so3_exp

K = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])


def _project(xyz, R, t):
    xc = xyz @ R.T + t
    return np.stack(
        [K[0, 0] * xc[:, 0] / xc[:, 2] + K[0, 2], K[1, 1] * xc[:, 1] / xc[:, 2] + K[1, 2]], axis=1
    )


def _scene(rng, n=10):
    """n model points (m) in front of the camera, the true pose, and anisotropic covariances (px²)."""
    xyz = rng.uniform(-0.05, 0.05, (n, 3))
    a = rng.uniform(-1, 1, 3)
    R = so3_exp(0.6 * a)
    t = np.array([0.01, -0.02, 0.45])
    A = rng.normal(size=(n, 2, 2))
    cov = A @ A.transpose(0, 2, 1) + np.diag([0.3, 2.0])  # eigenvalues from ~0.3 to ~10 px²
    return xyz, R, t, cov


def _noisy(rng, uv, cov):
    return uv + np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=uv.shape))


def test_chi2_of_a_known_residual_is_the_mahalanobis_sum_by_hand():
    # R = I, t = (0, 0, 1): the points (0, 0, 0) and (0.1, 0.2, 0) project to (320, 240) and (370, 336)
    xyz = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, 0.0]])
    R, t = np.eye(3), np.array([0.0, 0.0, 1.0])
    uv = np.array([[321.0, 242.0], [373.0, 336.0]])  # residuals e = (1, 2) and (3, 0)
    cov = np.array([[[4.0, 1.0], [1.0, 2.0]], [[9.0, 0.0], [0.0, 1.0]]])
    # eᵀΣ⁻¹e: Σ⁻¹ = [[2, -1], [-1, 4]] / 7 gives (2 - 4 + 16) / 7 = 2; (3² / 9) = 1. Sum 3 (identity Σ: 14).
    assert C.residual_chi2(xyz, uv, cov, K, R, t) == pytest.approx(3.0, abs=1e-9)
    assert C.chi2_dof(10) == 14 and C.chi2_dof(3) == 0
    # χ²₂ survival is exp(-x/2); P(χ²₄ ≥ x) = exp(-x/2)(1 + x/2)
    assert C.chi2_p_value(3.0, 2) == pytest.approx(math.exp(-1.5), rel=1e-12)
    assert C.chi2_p_value(3.0, 4) == pytest.approx(math.exp(-1.5) * 2.5, rel=1e-12)
    assert C.chi2_p_value(1e6, 4) < 1e-12 and C.chi2_p_value(5.0, 0) == 1.0  # large χ²: small p
    assert C.chi2_z(0.5) == pytest.approx(0.0, abs=1e-12) and C.chi2_z(norm.sf(2.0)) == pytest.approx(2.0)


def test_p_values_at_the_weighted_minimum_are_uniform_and_the_spread_predicts_the_error():
    rng = np.random.default_rng(7)
    n, p, p_wrong_dof, p_at_truth, p_no_inverse, p_identity, sq_actual, sq_pred = (
        8,
        [],
        [],
        [],
        [],
        [],
        [],
        [],
    )
    for _ in range(300):
        xyz, R, t, cov = _scene(rng, n)
        uv = _noisy(rng, _project(xyz, R, t), cov)
        s = C.pose_statistics(xyz, uv, cov, K, R, t, np.arange(n), n, None)
        assert s["dof"] == 2 * n - 6 and s["n_inliers"] == n
        p.append(s["p_value"])
        p_wrong_dof.append(chi2_dist.sf(s["chi2"], 2 * n))  # the residual dof without the 6 pose parameters
        p_at_truth.append(chi2_dist.sf(C.residual_chi2(xyz, uv, cov, K, R, t), 2 * n - 6))  # not minimised
        # "inverse not used": eᵀΣe, or ‖e‖² (Σ ignored), at the same minimising pose
        _, Rm, tm = C.min_residual_chi2(xyz, uv, cov, K, R, t)
        e = uv - _project(xyz, Rm, tm)
        p_no_inverse.append(chi2_dist.sf(np.einsum("ni,nij,nj->", e, cov, e), 2 * n - 6))
        p_identity.append(chi2_dist.sf(np.sum(e * e), 2 * n - 6))
        # the predicted spread against the actual displacement of the keypoints at the weighted pose
        d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2).max()
        sq_actual.append(np.mean(np.sum((xyz @ Rm.T + tm - (xyz @ R.T + t)) ** 2, axis=1)) / d**2)
        sq_pred.append(s["pose_spread"] ** 2)
    ks = kstest(p, "uniform")
    print(f"KS p: right {ks.pvalue:.3f}, dof 2n {kstest(p_wrong_dof, 'uniform').pvalue:.2g}, "
          f"at the true pose {kstest(p_at_truth, 'uniform').pvalue:.2g}, "
          f"Σ for Σ⁻¹ {kstest(p_no_inverse, 'uniform').pvalue:.2g}, "
          f"Σ ignored {kstest(p_identity, 'uniform').pvalue:.2g}")  # fmt: skip
    assert ks.pvalue > 0.01
    ratio = np.mean(sq_actual) / np.mean(sq_pred)
    print(f"mean squared keypoint displacement / predicted spread²: {ratio:.3f}")
    assert 0.8 < ratio < 1.25  # 300 draws: ~5 % sampling error
    # the same draws reject each broken statistic
    for broken in (p_wrong_dof, p_at_truth, p_no_inverse, p_identity):
        assert kstest(broken, "uniform").pvalue < 1e-4


def test_keypoints_that_do_not_fit_one_pose_are_flagged_and_consistent_ones_kept():
    rng = np.random.default_rng(3)
    xyz, R, t, cov = _scene(rng, 10)
    uv = _noisy(rng, _project(xyz, R, t), cov)
    good = C.decide(C.pose_statistics(xyz, uv, cov, K, R, t, np.arange(10), 10, 0.9), None)
    assert good["valid"] and good["reasons"] == [] and good["p_value"] >= 0.05 and not good["fitted"]
    bad_uv = uv.copy()
    bad_uv[:3] += [[12.0, -9.0], [-10.0, 11.0], [9.0, 10.0]]  # three detections of the wrong feature
    bad = C.decide(C.pose_statistics(xyz, bad_uv, cov, K, R, t, np.arange(10), 10, 0.9), None)
    assert not bad["valid"] and bad["p_value"] < 1e-6
    assert any(r.startswith("residuals inconsistent with the covariances") for r in bad["reasons"])
    few = C.decide(C.pose_statistics(xyz, uv, cov, K, R, t, np.arange(4), 10, 0.9), None)
    assert not few["valid"] and few["reasons"][0] == "too few inliers (4 < 5)"
    absent = C.decide(None, None, found=False)
    assert not absent["valid"] and absent["reasons"] == ["object not found"]


def _features(rng, n, correct):
    """Synthetic validation statistics: correct poses have z ~ N(0, 1), many inliers, a high localiser score and
    a small pose spread; wrong ones larger z, fewer inliers, lower scores, larger spreads. 2 % of the correct
    fall under the inlier floor."""
    if correct:
        z, frac, loc = rng.normal(0, 1, n), rng.beta(18, 2, n), rng.beta(8, 2, n)
        spread = np.exp(rng.normal(np.log(0.03), 0.4, n))
        n_inl = np.where(rng.uniform(size=n) < 0.02, 4, 12)
    else:
        z, frac, loc = rng.normal(2.5, 1.5, n), rng.beta(6, 4, n), rng.beta(3, 3, n)
        spread = np.exp(rng.normal(np.log(0.06), 0.6, n))
        n_inl = np.full(n, 8)
    return [
        {"chi2": 1.0, "dof": 2 * int(k) - 6, "p_value": float(ndtr(-zz)), "n_inliers": int(k),
         "inlier_fraction": float(f), "localizer_score": float(s), "pose_spread": float(sp)}
        for zz, f, s, sp, k in zip(z, frac, loc, spread, n_inl)
    ]  # fmt: skip


def test_a_fitted_threshold_holds_its_false_alarm_rate_on_fresh_draws():
    # the threshold rule by hand: scores 1..100, 5 % -> k = 5 flagged -> τ between the 5th and 6th
    assert C.false_alarm_threshold(np.arange(100, 0, -1.0), 0.05) == 5.5
    assert C.false_alarm_threshold(np.arange(1, 101.0), 0.05, n_refused=2) == 3.5  # 2 already refused
    assert C.false_alarm_threshold(np.arange(1, 101.0), 0.05, n_refused=9) == 1.0  # over budget: flag no more
    rng = np.random.default_rng(11)
    stats = _features(rng, 1500, True) + _features(rng, 500, False)
    y = [True] * 1500 + [False] * 500
    params = C.check_params(C.fit_pose_confidence(stats, y, 0.05, fitted_on="synthetic"))
    assert params["score"] == "logistic" and params["fitted_on"] == "synthetic"
    assert params["validation_false_alarm"] == pytest.approx(0.05, abs=1.0 / 1500)
    w = params["logistic"]["weights"]
    # larger z or spread: less likely correct; more inliers, a higher localiser score: more
    assert w[0] < 0 and w[1] > 0 and w[2] > 0 and w[3] < 0
    fresh_c, fresh_w = _features(rng, 40000, True), _features(rng, 5000, False)
    fa = np.mean([not C.decide(s, params)["valid"] for s in fresh_c])
    det = np.mean([not C.decide(s, params)["valid"] for s in fresh_w])
    det_chi2 = np.mean([s["p_value"] < params["term_thresholds"]["p_value"] for s in fresh_w])
    print(f"fresh draws: false alarm {fa:.4f}, wrong flagged {det:.3f} (χ² alone at 5 %: {det_chi2:.3f})")
    assert (
        abs(fa - 0.05) < 0.012
    )  # 40000 draws: binomial sd 0.001; the fit's own spread (1500 correct) ~0.006
    assert det > det_chi2 + 0.05  # the combination adds to the χ² alone
    # with a handful of wrong poses no weights are fitted: the spread alone, its threshold on the correct poses
    few = C.check_params(C.fit_pose_confidence(stats[:1500] + stats[1500:1505], y[:1505], 0.05))
    assert few["score"] == "pose_spread" and few["logistic"] is None
    fa_few = np.mean([not C.decide(s, few)["valid"] for s in fresh_c])
    print(f"spread score: false alarm {fa_few:.4f}")
    assert abs(fa_few - 0.05) < 0.012


def test_the_roc_curve_by_hand():
    scores = np.array([0.1, 0.2, 0.3, 0.4, 0.9])
    correct = np.array([False, False, True, True, True])
    refused = np.array([False, False, False, False, True])  # the correct 0.9 is under the inlier floor
    roc = C.roc_curve(scores, correct, refused)
    # τ = 0.1, 0.2, 0.3, 0.4, 0.9, 0.9+: wrong flagged 0, ½, 1, 1, 1, 1; correct flagged ⅓, ⅓, ⅓, ⅔, 1, 1
    assert roc["detection"] == pytest.approx([0, 0.5, 1, 1, 1, 1])
    assert roc["false_alarm"] == pytest.approx([1 / 3, 1 / 3, 1 / 3, 2 / 3, 1, 1])
    # trapezoid through (0, 0), (⅓, 0) ... (⅓, 1), (1, 1): area ⅔
    assert roc["auc"] == pytest.approx(2 / 3)
    assert roc["detection_at_5pct"] is None  # the floor alone flags a third of the correct
    assert C.roc_curve(scores, correct, None, 0.4)["detection_at_5pct"] == 1.0


def test_the_evaluation_counts_wrong_poses_flagged_and_correct_kept():
    from keyloc.convert.symmetry import identity_only
    from keyloc.score.evaluate import ObjectModel, Run, TargetRecord, confidence_aggregates, redecide
    from keyloc.score.recall import Model

    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (50, 3))
    d = float(np.linalg.norm(pts[:, None] - pts[None], axis=2).max())
    obj = ObjectModel(Model(pts=pts, diameter=d, syms=identity_only(), faces=None), False, pts[:8])
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    run = Run("r", {})
    # (pose offset along x as a fraction of d, p-value): two correct kept, one correct flagged, two wrong
    # poses of which one is flagged, one frame without a pose
    cases = [(0.0, 0.5), (0.02, 0.3), (0.05, 1e-4), (0.3, 0.2), (0.5, 1e-6), (None, None)]
    for i, (off, p) in enumerate(cases):
        if off is None:
            pose, conf_ = {"success": False}, C.decide(None, None)
        else:
            pose = {
                "success": True,
                "R": R.tolist(),
                "t": (t + [off * d, 0, 0]).tolist(),
                "inliers": list(range(8)),
            }
            stats = {"chi2": 1.0, "dof": 10, "p_value": p, "n_inliers": 8, "inlier_fraction": 1.0,
                     "localizer_score": 0.9, "pose_spread": 0.01}  # fmt: skip
            conf_ = C.decide(stats, None)
        run.records.append(
            TargetRecord(
                0,
                i,
                1,
                0,
                K,
                640,
                480,
                R,
                t,
                np.zeros((8, 2)),
                None,
                np.array([0, 0, 10.0, 10.0]),
                100.0,
                np.zeros((8, 2)),
                np.broadcast_to(np.eye(2), (8, 2, 2)),
                np.ones(8),
                np.ones(8, bool),
                pose,
                confidence=conf_,
            )  # fmt: skip
        )
    run.absent = [
        {**C.decide(None, None, found=False), "found": False},
        {**C.decide(None, None), "found": True},
    ]
    a = confidence_aggregates(run, {1: obj})
    assert (a["n_correct"], a["n_wrong"], a["n_no_pose"]) == (3, 2, 1) and not a["fitted"]
    assert a["correct_kept"] == pytest.approx(2 / 3) and a["wrong_flagged"] == 0.5
    assert a["wrong_or_no_pose_flagged"] == pytest.approx(2 / 3) and a["threshold"] == 0.05
    assert a["absent"] == {"n_images": 2, "flagged": 1.0, "not_found": 0.5}
    # the ROC over the p-values: τ = 1e-6 flags nothing, 1e-4 the wrong 1e-6, ... 0.5+ everything
    assert a["roc"]["detection"] == pytest.approx([0, 0.5, 0.5, 1, 1, 1])
    assert a["roc"]["false_alarm"] == pytest.approx([0, 0, 1 / 3, 1 / 3, 2 / 3, 1])
    # after a fit (here: the spread score, a threshold no pose reaches) every record is decided again
    params = {**_params(), "score": "pose_spread", "logistic": None, "threshold": 0.999}
    redecide(run, C.check_params(params))
    b = confidence_aggregates(run, {1: obj})
    assert b["fitted"] and b["threshold"] == 0.999 and b["correct_kept"] == 0.0 and b["wrong_flagged"] == 1.0


def _params():
    rng = np.random.default_rng(1)
    return C.fit_pose_confidence(
        _features(rng, 100, True) + _features(rng, 30, False), [True] * 100 + [False] * 30
    )


@pytest.mark.parametrize(
    "change, field",
    [
        ({"format": "other"}, "pose_confidence.format"),
        ({"version": 1}, "pose_confidence.version"),
        ({"features": ["chi2_z"]}, "pose_confidence.features"),
        ({"score": "median"}, "pose_confidence.score"),
        ({"threshold": "high"}, "pose_confidence.threshold"),
        ({"threshold": 1.5}, "pose_confidence.threshold"),
        ({"false_alarm": float("nan")}, "pose_confidence.false_alarm"),
        ({"min_inliers": 3}, "pose_confidence.min_inliers"),
        ({"logistic": None}, "pose_confidence.logistic"),
        ({"logistic": {"weights": [1.0, 2.0]}}, "pose_confidence.logistic.mean"),
        ({"term_thresholds": {"area": 0.1}}, "pose_confidence.term_thresholds.area"),
    ],
)
def test_bad_parameters_raise_a_value_error_naming_the_field(change, field):
    params = C.check_params(_params())
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        C.check_params({**params, **change})


def test_bad_logistic_vectors_name_their_field():
    params = _params()
    for key, value in (
        ("weights", [1.0, 2.0]),
        ("scale", [1.0, 0.0, 1.0]),
        ("mean", [0.0, float("inf"), 0.0]),
    ):
        lg = {**params["logistic"], key: value}
        with pytest.raises(ValueError, match=rf"pose_confidence\.logistic\.{key}"):
            C.check_params({**params, "logistic": lg})
    with pytest.raises(ValueError, match=r"pose_confidence\.logistic\.bias"):
        C.check_params({**params, "logistic": {**params["logistic"], "bias": None}})


def test_validation_records_are_rescaled_to_the_new_calibration_before_the_fit():
    from clients.two_stage_settings import records_statistics
    from keyloc.score.pose_error import model_diameter

    rng = np.random.default_rng(5)
    records, truth = [], []
    for i in range(6):
        xyz, R, t, cov = _scene(rng, 10)
        uv = _noisy(rng, _project(xyz, R, t), cov)
        Rp = so3_exp(np.array([0.5, 0.0, 0.0])) @ R if i % 3 == 2 else R  # a third reported at a wrong pose
        pose = {"success": True, "R": Rp.tolist(), "t": t.tolist(), "inliers": list(range(10))}
        # the NN service applied a scale 0.5 to raw covariances 4Σ, so it reported 2Σ
        est = {"found": True, "pose": pose, "uv": uv, "cov": 2.0 * cov, "score": np.full(10, 0.8),
               "used": np.ones(10, bool), "nn": {"covariance": {"scale": [0.5] * 10}},
               "confidence": {"localizer_score": 0.9}, "keypoints_xyz": xyz}  # fmt: skip
        records.append({"est": est, "R": R, "t": t, "K": K})
        truth.append(C.pose_statistics(xyz, uv, cov, K, Rp, np.asarray(t), np.arange(10), 10, 0.9))
    # the new calibration scales raw covariances by 0.25 (globally, or in the score bin of 0.8): back to Σ
    for cal in ({"scales": {"softmax": 0.25}}, {"softmax_bins": {"edges": [0.5], "scales": [1.0, 0.25]}}):
        diameter = max(model_diameter(r["est"]["keypoints_xyz"]) for r in records)
        stats, correct = records_statistics(records, cal, records[0]["est"]["keypoints_xyz"], diameter)
        assert correct == [True, True, False] * 2
        for s, ref in zip(stats, truth):
            assert s["chi2"] == pytest.approx(ref["chi2"], rel=1e-9) and s["localizer_score"] == 0.9
    del records[0]["est"]["keypoints_xyz"]  # the in-process estimates of keyloc train --pool: not fitted here
    assert records_statistics(records, {}, records[1]["est"]["keypoints_xyz"], 0.1) is None


def test_the_predict_result_over_the_sockets_carries_the_stored_confidence(
    tmp_path, scene_service, nn_service
):
    from clients.cmd_evaluate import store_pose_confidence
    from clients.predictor import PredictConfig, Predictor, load_keypoint_set, pose_statistics
    from clients.stream import object_geometry
    from keyloc.assets import default_object_path
    from keyloc.camera import Camera
    from keyloc.mesh import load_mesh
    from nn_server import checkpoint as CK
    from nn_server.two_stage.model import ObjectGeometry, TwoStage, TwoStageConfig
    from tests._control_common import write_keypoints

    lm = load_mesh(default_object_path(), "m")
    ks = load_keypoint_set(write_keypoints(tmp_path / "kp.json", lm, lm.mesh.vertices[::16]))
    tiny = {
        "crop_size": 48,
        "localizer_hw": [48, 64],
        "keypoint_model": {"name": "cropnet", "stem": 16, "widths": [16, 32, 48], "decoder": 24},
        "localizer_model": {"name": "centernet", "stem": 8, "widths": [12, 24, 32], "decoder": 16},
    }
    camera = Camera(np.array([[160.0, 0, 79.5], [0, 160.0, 59.5], [0, 0, 1]]), 160, 120)
    image = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    params = _params()
    for min_score in (0.0, 0.2):  # 0: an untrained localiser always "finds"; 0.2: it finds nothing
        m = TwoStage(TwoStageConfig.from_dict({**tiny, "min_score": min_score}), ks.names, ks.sha256, ks.xyz,
                     ObjectGeometry(**object_geometry(lm)))  # fmt: skip
        path = m.save(tmp_path / f"m{min_score}.pt")
        store_pose_confidence(path, params)
        assert CK.load_checkpoint(path)["calibration"]["pose_confidence"] == params
        assert not path.with_name(path.name + ".tmp").exists()
        with Predictor(scene_service, nn_service, path, ks, PredictConfig(mc=2)) as pr:
            res = pr.predict(image, camera)
        c = res["confidence"]
        assert c["fitted"] and c["threshold"] == params["threshold"] and isinstance(c["valid"], bool)
        if min_score == 0.2:
            assert res["found"] is False and c["valid"] is False and c["reasons"] == ["object not found"]
            continue
        # the confidence is the one of the returned keypoints and pose, with the stored parameters
        uv = np.array([k["uv"] for k in res["keypoints"]])
        cov = np.array([k["cov"] for k in res["keypoints"]])
        used = np.array([k["used"] for k in res["keypoints"]])
        stats = pose_statistics(ks.xyz, uv, cov, used, res["pose"], camera.K, res["localizer_score"])
        assert c == C.decide(stats, params)
        print(f"untrained model: pose {res['pose']['success']}, confidence {c}")
