"""Pose confidence: does a pose agree with the keypoints and their covariances, and should it be trusted?

Plain functions over numpy arrays, one statistic each; `decide` puts them together into the `confidence` object
of the predict result (docs/formats.md section 6, docs/guide/convert.md "Pose confidence").

The statistics, for the n inlier keypoints of a pose (model points xᵢ, detections uvᵢ with 2x2 covariances Σᵢ):

- `residual_chi2`: χ² = Σᵢ eᵢᵀ Σᵢ⁻¹ eᵢ with eᵢ = uvᵢ − π(K, R·xᵢ + t), at a given pose.
- `min_residual_chi2`: the same minimised over the pose (the covariance-weighted refinement of refine.py started
  at the PnP pose). If the detections are the true projections plus Gaussian noise of covariance Σᵢ, this
  minimum is χ²-distributed with `chi2_dof` = 2n − 6 degrees of freedom (2n residuals, 6 pose parameters fitted;
  exact for a linear model, first-order here). At the unweighted LM pose that keyloc reports the sum is larger
  (that pose does not minimise it) by an amount that depends on how unequal the Σᵢ are, so the test is run at
  the minimum whatever PnP refinement produced the reported pose.
- `chi2_p_value`: P(χ²_dof ≥ χ²) (scipy.stats.chi2.sf); small when the residuals are too large for the
  covariances, i.e. the keypoints do not fit one rigid pose as well as the network claims.
- `inlier_fraction`: n_inliers / n_used, the share of the keypoints given to PnP that RANSAC kept.
- the localiser score: the peak score (0..1) of the two-stage localiser's first pass, as the NN service gives it.
- `pose_spread`: how far the pose is expected to be off, from the same inliers and covariances: the RMS over the
  keypoints of the camera-frame displacement δx = −[R·x]×·δθ + δt predicted by the first-order pose
  covariance cov6 = (J_wᵀJ_w)⁻¹ at the weighted minimum (refine.pose_covariance), divided by the keypoint set's
  diameter. A pose that is consistent with its keypoints can still be off by more than the 0.1 d of ADD when
  they are few, close together or uncertain; the χ² cannot see that, the spread can.

RANSAC (5 px) drops the keypoints that do not fit, so the χ² of the inliers is truncated and its p-value is
nominal only; a wrong pose can also fit a few keypoints well, and most wrong poses of a trained model are near
misses (ADD just above 0.1 d) that fit their keypoints. The terms are therefore combined, and the threshold is
set on data:

- `features`: f = (z, inlier_fraction, localizer_score, log pose_spread) with z = Φ⁻¹(1 − p) the p-value as a
  standard-normal score (clipped to [−Z_CLIP, Z_CLIP]; ≈ N(0, 1) under the model, large when the residuals
  are too large). A missing localiser score (single-stage models) is taken as 1.
- the score s, one of two kinds ("score" in the parameters):
  - "logistic": s = σ(b + Σₖ wₖ·(fₖ − μₖ)/σₖ) in (0, 1), read as P(correct pose | f) on the validation
    distribution; `fit_pose_confidence` fits (w, b) by L2-regularised logistic regression (Newton's method)
    on validation poses labelled correct (ADD(-S) < 0.1 d) or wrong. Used when the validation set has at least
    MIN_WRONG_FOR_LOGISTIC wrong poses: weights fitted on a handful of failures do not carry over.
  - "pose_spread": s = exp(−½·(pose_spread / 0.1)²), the spread alone (the best single term on the demo's
    renders, docs/guide/convert.md), which needs no wrong poses to fit: only its threshold is set on data.
- the threshold τ: the score below which at most `false_alarm` (default 5 %) of the correct validation poses
  fall (`false_alarm_threshold`).
- `decide`: valid = found ∧ pose.success ∧ n_inliers ≥ MIN_INLIERS ∧ s ≥ τ. Its `reasons` name what
  failed: the localiser's not-found reply, no PnP pose, too few inliers, and each term that is worse than the
  same false-alarm quantile of that term alone on the correct validation poses ("residuals inconsistent with
  the covariances", "few inliers", "weak localiser score", "pose uncertain"); "score below the threshold" when
  no single term is.

Without fitted parameters (a model without calibration["pose_confidence"]) the score is the χ² p-value itself
and τ = `false_alarm`: the plain χ² test at that level, which holds it only if the covariances are calibrated
and RANSAC dropped no correct keypoint.

The logistic is fitted on the poses that pass the inlier floor only (below it a pose is refused whatever its
score; with 2n − 6 ≤ 4 dof its χ² says little), and τ counts the correct poses that the floor refuses against
the false-alarm budget. A pose whose χ² cannot be computed (a covariance not finite and positive definite)
has p_value and pose_spread None, z = 0 (no evidence either way) and log pose_spread = 0 (a spread of one
diameter: not trusted).

The fitted parameters are a small JSON dict (`fit_pose_confidence`'s return value), stored in the checkpoint's
calibration dict under "pose_confidence" (`keyloc evaluate --fit-confidence` on a validation set writes it;
the two-stage validation of `keyloc demo` fits it too, clients/two_stage_settings.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.special import chdtrc, expit, ndtri

from keyloc.convert.refine import (
    pose_covariance,
    project_with_jacobian,
    refine_weighted,
    skew,
    whitening_factors,
)

FORMAT = "keyloc.pose_confidence"
VERSION = 2  # 2: the pose spread joined the features
DEFAULT_FALSE_ALARM = 0.05
# EPnP and RANSAC need 4 points, and 4 give only 2 residual degrees of freedom: a wrong pose fits 4 points of
# anything. 5 inliers (4 dof) is the least that the χ² can say something about.
MIN_INLIERS = 5
Z_CLIP = 10.0  # |z| beyond 10 (p < 1e-23) carries no more information and would dominate a logistic fit
FEATURES = ("chi2_z", "inlier_fraction", "localizer_score", "log_pose_spread")
DEFAULT_L2 = 1.0  # ridge on the standardised weights: ~100 validation poses, 4 features
SCORES = ("logistic", "pose_spread")
# fewer wrong validation poses than this: the pose spread alone, its threshold set on the correct poses
MIN_WRONG_FOR_LOGISTIC = 10
SPREAD_SCALE = 0.1  # the "pose_spread" score exp(−½·(spread / 0.1)²): 0.61 at a spread of 0.1 of the diameter
SPREAD_CLIP = (1e-6, 1.0)


# ---------------------------------------------------------------------------------------------- statistics


def residual_chi2(
    xyz: np.ndarray, uv: np.ndarray, cov: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray
) -> float:
    """χ² = Σᵢ eᵢᵀ Σᵢ⁻¹ eᵢ, eᵢ = uvᵢ − π(K, R·xᵢ + t): the covariance-weighted squared reprojection residuals of
    model points xyz [n, 3] (m) detected at uv [n, 2] (px) with covariances cov [n, 2, 2] (px²), at the pose
    (R, t) (x_cam = R·x + t, pinhole K). Raises ValueError for a covariance that is not positive definite."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    Lt = whitening_factors(cov)
    proj, _ = project_with_jacobian(xyz, np.asarray(R, np.float64), np.asarray(t, np.float64), K)
    r = np.einsum("nij,nj->ni", Lt, uv - proj)
    return float(np.sum(r * r))


def min_residual_chi2(
    xyz: np.ndarray, uv: np.ndarray, cov: np.ndarray, K: np.ndarray, R0: np.ndarray, t0: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """min over (R, t) of `residual_chi2`, from the start pose (R0, t0) (the PnP pose): (χ², R, t) at the
    minimum, by refine.refine_weighted. χ²_{2n−6} under the Gaussian model. Falls back to the start pose when
    the refinement ends above it (it never should; a guard against a diverged solve)."""
    at_start = residual_chi2(xyz, uv, cov, K, R0, t0)
    res = refine_weighted(xyz, uv, K, cov, np.asarray(R0, np.float64), np.asarray(t0, np.float64))
    at_min = residual_chi2(xyz, uv, cov, K, res.R, res.t)
    if not math.isfinite(at_min) or at_min > at_start:
        return at_start, np.asarray(R0, np.float64), np.asarray(t0, np.float64).ravel()
    return at_min, res.R, res.t


def chi2_dof(n_inliers: int) -> int:
    """Degrees of freedom of the inliers' χ²: 2n − 6 (two residuals per keypoint, six pose parameters)."""
    return 2 * int(n_inliers) - 6


def chi2_p_value(chi2: float, dof: int) -> float:
    """P(χ²_dof ≥ chi2) (scipy.special.chdtrc; = scipy.stats.chi2.sf); 1.0 when dof ≤ 0 (the pose fits the
    points exactly whatever they are, so there is nothing to test)."""
    if dof <= 0:
        return 1.0
    return float(chdtrc(dof, chi2))


def chi2_z(p_value: float | None) -> float:
    """z = Φ⁻¹(1 − p) = −Φ⁻¹(p) (scipy.special.ndtri; = scipy.stats.norm.isf(p)), clipped to [−Z_CLIP,
    Z_CLIP]: the p-value as a standard-normal score, N(0, 1) under the model, large for residuals too large for
    the covariances. 0 for None (no test)."""
    if p_value is None:
        return 0.0
    z = -float(ndtri(min(max(float(p_value), 1e-300), 1.0)))
    return float(np.clip(z, -Z_CLIP, Z_CLIP))


def inlier_fraction(n_inliers: int, n_used: int) -> float:
    """n_inliers / n_used: the share of the keypoints given to PnP that its RANSAC kept (0 when none was used)."""
    return float(n_inliers) / float(n_used) if n_used > 0 else 0.0


# ---------------------------------------------------------------------------------------------- combination


def pose_spread(xyz_all: np.ndarray, R: np.ndarray, cov6: np.ndarray | None) -> float | None:
    """The RMS over the keypoints xyz_all [K, 3] (m) of the camera-frame displacement δx = −[R·x]×·δθ + δt that
    the pose covariance cov6 (ordered δθ, δt; refine.py) predicts, divided by the set's diameter (the largest
    distance between two keypoints): sqrt(mean_k tr(J_k·cov6·J_kᵀ)) / diameter. None without cov6."""
    if cov6 is None:
        return None
    xyz_all = np.asarray(xyz_all, np.float64).reshape(-1, 3)
    d = np.linalg.norm(xyz_all[:, None, :] - xyz_all[None, :, :], axis=2).max() if len(xyz_all) > 1 else 0.0
    if not d > 0:
        return None
    Rx = xyz_all @ np.asarray(R, np.float64).T
    J = np.concatenate(
        [-np.stack([skew(a) for a in Rx]), np.broadcast_to(np.eye(3), (len(Rx), 3, 3))], axis=2
    )
    tr = np.einsum("kij,jl,kil->", J, np.asarray(cov6, np.float64), J) / len(Rx)
    return float(math.sqrt(max(tr, 0.0)) / d) if math.isfinite(tr) else None


def features(
    chi2_z_value: float, inlier_frac: float, localizer_score: float | None, spread: float | None = None
) -> np.ndarray:
    """The combined score's inputs f = (z, inlier fraction, localiser score, log pose spread), in FEATURES
    order; a missing localiser score (a single-stage model) is 1, a missing spread 1 diameter (log 0)."""
    loc = 1.0 if localizer_score is None else float(localizer_score)
    sp = 1.0 if spread is None else float(np.clip(spread, *SPREAD_CLIP))
    return np.array([chi2_z_value, inlier_frac, loc, math.log(sp)], np.float64)


def combined_score(f: np.ndarray, params: dict) -> float:
    """s = σ(b + Σₖ wₖ·(fₖ − μₖ)/σₖ), the fitted logistic combination (params from fit_pose_confidence)."""
    lg = params["logistic"]
    x = (np.asarray(f, np.float64) - np.asarray(lg["mean"])) / np.asarray(lg["scale"])
    return float(expit(float(lg["bias"]) + float(np.dot(np.asarray(lg["weights"]), x))))


def spread_score(spread: float | None) -> float:
    """exp(−½·(spread / SPREAD_SCALE)²): 1 for a pose predicted exact, 0 without a spread."""
    if spread is None:
        return 0.0
    return float(math.exp(-0.5 * (float(spread) / SPREAD_SCALE) ** 2))


def score_of(stats: dict, params: dict | None) -> float:
    """The score that `decide` compares with the threshold: the fitted logistic combination or the spread
    score (params["score"]), or without parameters the χ² p-value (1 when there is no χ² test)."""
    if params is None:
        return 1.0 if stats["p_value"] is None else float(stats["p_value"])
    if params.get("score", "logistic") == "logistic":
        return combined_score(_features_of(stats), params)
    return spread_score(stats.get("pose_spread"))


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = DEFAULT_L2, iterations: int = 50) -> dict:
    """L2-regularised logistic regression P(y = 1 | x) = σ(b + w·(x − μ)/σ) by Newton's method on the
    penalised log-likelihood Σ log p(yᵢ | xᵢ) − l2/2·|w|² (the bias unpenalised); features standardised by
    their mean μ and standard deviation σ (1 where constant). Returns {"mean", "scale", "weights", "bias"}."""
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64)
    mu = X.mean(axis=0)
    sd = X.std(axis=0)
    sd = np.where(sd > 1e-12, sd, 1.0)
    A = np.hstack([np.ones((len(X), 1)), (X - mu) / sd])
    theta = np.zeros(A.shape[1])
    penalty = np.full(A.shape[1], float(l2))
    penalty[0] = 0.0
    for _ in range(iterations):
        p = expit(A @ theta)
        grad = A.T @ (y - p) - penalty * theta
        H = (A * (p * (1 - p))[:, None]).T @ A + np.diag(penalty) + 1e-9 * np.eye(A.shape[1])
        step = np.linalg.solve(H, grad)
        theta += step
        if np.max(np.abs(step)) < 1e-10:
            break
    return {"mean": mu.tolist(), "scale": sd.tolist(), "weights": theta[1:].tolist(), "bias": float(theta[0])}


def false_alarm_threshold(
    scores_correct: np.ndarray, false_alarm: float = DEFAULT_FALSE_ALARM, n_refused: int = 0
) -> float:
    """τ such that the rule "flag when s < τ" flags at most ⌊false_alarm·m⌋ of m correct poses, `n_refused` of
    which are flagged already whatever their score (the inlier floor) and the others scored `scores_correct`.
    With those scores sorted s₁ ≤ … ≤ s_r and k = ⌊false_alarm·m⌋ − n_refused, τ = (s_k + s_{k+1})/2, so the
    rule flags exactly the k lowest (ties aside); τ = s₁ (flags none) when k ≤ 0, s_r when k ≥ r."""
    s = np.sort(np.asarray(scores_correct, np.float64))
    if s.size == 0:
        raise ValueError("no correct poses to set the threshold on")
    m = s.size + int(n_refused)
    k = int(math.floor(false_alarm * m + 1e-9)) - int(n_refused)
    if k <= 0:
        return float(s[0])
    if k >= s.size:
        return float(s[-1])
    return float(0.5 * (s[k - 1] + s[k]))


def fit_pose_confidence(
    stats: Sequence[dict],
    correct: Sequence[bool],
    false_alarm: float = DEFAULT_FALSE_ALARM,
    l2: float = DEFAULT_L2,
    fitted_on: str | None = None,
) -> dict:
    """Fit the combined score and its threshold on VALIDATION poses (never the held-out set the figures are
    reported on). stats: one `pose_statistics` dict per pose that PnP found, correct: whether each is
    (ADD(-S) < 0.1 d). Returns the JSON dict stored as the checkpoint's calibration["pose_confidence"]:
    {"format", "version", "features", "score", "logistic" (None for the spread score), "threshold",
    "false_alarm", "term_thresholds",
    "min_inliers", "n_correct", "n_wrong", "validation_false_alarm", "validation_detection", "fitted_on"}.
    Raises ValueError when there are too few poses of either kind."""
    if not 0.0 < float(false_alarm) < 1.0:
        raise ValueError(f"false_alarm must be in (0, 1), got {false_alarm}")
    y = np.asarray(correct, bool).ravel()
    if len(stats) != len(y):
        raise ValueError(f"{len(stats)} statistics for {len(y)} labels")
    eligible = np.array([int(s["n_inliers"]) >= MIN_INLIERS for s in stats], bool)
    if (y & eligible).sum() < 2:
        raise ValueError(
            f"need at least 2 correct poses with {MIN_INLIERS}+ inliers to fit the confidence "
            f"(got {int((y & eligible).sum())} of {int(y.sum())} correct)"
        )
    X = np.stack([_features_of(s) for s in stats]) if len(stats) else np.zeros((0, len(FEATURES)))
    params: dict = {
        "format": FORMAT,
        "version": VERSION,
        "features": list(FEATURES),
        "score": "logistic",
        "logistic": None,
        "false_alarm": float(false_alarm),
        "min_inliers": MIN_INLIERS,
    }
    if (~y & eligible).sum() >= MIN_WRONG_FOR_LOGISTIC:
        params["logistic"] = fit_logistic(X[eligible], y[eligible], l2)
    else:
        params["score"] = "pose_spread"
    scores = np.array([score_of(s, params) for s in stats], np.float64)
    ok = y & eligible
    # the threshold holds the rate over all correct poses, those already refused by the inlier floor included
    tau = false_alarm_threshold(scores[ok], false_alarm, n_refused=int((y & ~eligible).sum()))
    params["threshold"] = tau
    # per-term thresholds at the same rate, for the reasons only (the decision is the combined score's)
    pv = np.array([1.0 if s["p_value"] is None else s["p_value"] for s in stats], np.float64)
    params["term_thresholds"] = {
        "p_value": false_alarm_threshold(pv[ok], false_alarm),
        "inlier_fraction": false_alarm_threshold(X[ok, 1], false_alarm),
        "localizer_score": false_alarm_threshold(X[ok, 2], false_alarm),
        # the spread is bad when LARGE: the (1 − false_alarm) quantile, through −log spread
        "pose_spread": float(math.exp(-false_alarm_threshold(-X[ok, 3], false_alarm))),
    }
    flagged = ~eligible | (scores < tau)
    params.update(
        {
            "n_correct": int(y.sum()),
            "n_wrong": int((~y).sum()),
            "validation_false_alarm": float(flagged[y].mean()),
            "validation_detection": float(flagged[~y].mean()) if (~y).any() else None,
            "fitted_on": fitted_on,
        }
    )
    return params


def roc_curve(
    scores: np.ndarray, correct: np.ndarray, refused: np.ndarray | None = None, false_alarm: float = 0.05
) -> dict:
    """The ROC of the rule "flag a pose when it is refused (the inlier floor) or its score s < τ", swept over τ:
    for each τ in the sorted distinct scores and one above the largest, false_alarm = flagged correct / correct
    and detection = flagged wrong / wrong. Returns {"threshold", "false_alarm", "detection", "auc" (trapezoid
    from (0, 0) to (1, 1)), "detection_at_5pct" (the largest detection at false_alarm ≤ `false_alarm`; the key
    keeps its name for other rates), "threshold_at_5pct"}; empty lists and None when either class is empty."""
    s = np.asarray(scores, np.float64).ravel()
    y = np.asarray(correct, bool).ravel()
    ref = np.zeros(s.shape, bool) if refused is None else np.asarray(refused, bool).ravel()
    empty = {"threshold": [], "false_alarm": [], "detection": [], "auc": None,
             "detection_at_5pct": None, "threshold_at_5pct": None}  # fmt: skip
    if not y.any() or y.all():
        return empty
    taus = np.unique(s)
    taus = np.append(taus, np.nextafter(taus[-1], np.inf))
    sc, sw = np.sort(s[y & ~ref]), np.sort(s[~y & ~ref])
    fa = (np.searchsorted(sc, taus, "left") + int((y & ref).sum())) / y.sum()
    det = (np.searchsorted(sw, taus, "left") + int((~y & ref).sum())) / (~y).sum()
    xs = np.concatenate([[0.0], fa, [1.0]])
    ys = np.concatenate([[0.0], det, [1.0]])
    auc = float(np.sum(np.diff(xs) * (ys[1:] + ys[:-1]) / 2))
    ok = fa <= false_alarm + 1e-12
    best = int(np.argmax(np.where(ok, det, -1.0))) if ok.any() else None
    return {
        "threshold": taus.tolist(),
        "false_alarm": fa.tolist(),
        "detection": det.tolist(),
        "auc": auc,
        "detection_at_5pct": None if best is None else float(det[best]),
        "threshold_at_5pct": None if best is None else float(taus[best]),
    }


def _number(params: dict, key: str, lo: float = -math.inf, hi: float = math.inf, where: str = "") -> float:
    name = f"pose_confidence.{where}{key}"
    v = params.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    if not lo <= float(v) <= hi:
        raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


def _vector(lg: dict, key: str, positive: bool = False) -> None:
    name = f"pose_confidence.logistic.{key}"
    v = lg.get(key)
    if (
        not isinstance(v, list | tuple)
        or len(v) != len(FEATURES)
        or any(isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) for x in v)
    ):
        raise ValueError(f"{name} must be {len(FEATURES)} finite numbers (one per feature), got {v!r}")
    if positive and any(x <= 0 for x in v):
        raise ValueError(f"{name} must be > 0, got {v!r}")


def check_params(params: dict) -> dict:
    """The stored parameters, checked field by field; a ValueError names the first bad field
    ("pose_confidence.<field>: ...")."""
    if not isinstance(params, dict):
        raise ValueError(f"pose_confidence must be a dict, got {type(params).__name__}")
    if params.get("format") != FORMAT:
        raise ValueError(f"pose_confidence.format must be {FORMAT!r}, got {params.get('format')!r}")
    if params.get("version") != VERSION:
        raise ValueError(
            f"pose_confidence.version {params.get('version')!r} is not supported (want {VERSION}; fit it again: "
            "keyloc evaluate --fit-confidence on the validation set)"
        )
    if list(params.get("features") or []) != list(FEATURES):
        raise ValueError(f"pose_confidence.features must be {list(FEATURES)}, got {params.get('features')!r}")
    kind = params.get("score", "logistic")
    if kind not in SCORES:
        raise ValueError(f"pose_confidence.score must be one of {list(SCORES)}, got {kind!r}")
    if kind == "logistic":
        lg = params.get("logistic")
        if not isinstance(lg, dict):
            raise ValueError(f"pose_confidence.logistic must be a dict, got {lg!r}")
        _vector(lg, "mean")
        _vector(lg, "scale", positive=True)
        _vector(lg, "weights")
        _number(lg, "bias", where="logistic.")
    _number(params, "threshold", 0.0, 1.0)
    _number(params, "false_alarm", 0.0, 1.0)
    n = params.get("min_inliers", MIN_INLIERS)
    if isinstance(n, bool) or not isinstance(n, int) or n < 4:
        raise ValueError(f"pose_confidence.min_inliers must be an integer >= 4, got {n!r}")
    terms = params.get("term_thresholds") or {}
    if not isinstance(terms, dict):
        raise ValueError(f"pose_confidence.term_thresholds must be a dict, got {terms!r}")
    for k in terms:
        if k not in TERMS:
            raise ValueError(f"pose_confidence.term_thresholds.{k}: unknown term (one of {list(TERMS)})")
        _number(terms, k, 0.0, 1.0 if k != "pose_spread" else math.inf, where="term_thresholds.")
    return params


TERMS = ("p_value", "inlier_fraction", "localizer_score", "pose_spread")


def _features_of(stats: dict) -> np.ndarray:
    return features(
        chi2_z(stats["p_value"]), stats["inlier_fraction"], stats["localizer_score"], stats.get("pose_spread")
    )


# ---------------------------------------------------------------------------------------------- one pose


def pose_statistics(
    xyz: np.ndarray,
    uv: np.ndarray,
    cov: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    inliers: np.ndarray,
    n_used: int,
    localizer_score: float | None,
) -> dict:
    """The statistics of one pose: {"chi2", "dof", "p_value", "n_inliers", "inlier_fraction",
    "localizer_score", "pose_spread"}. xyz [K, 3], uv [K, 2], cov [K, 2, 2] are the full keypoint list;
    inliers index it. The χ² is `min_residual_chi2` over the inliers from (R, t), the spread `pose_spread` of
    the weighted pose covariance at that minimum; chi2, p_value and pose_spread are None (no test) when a
    covariance is not finite and positive definite or there are fewer than 3 inliers."""
    inl = np.asarray(inliers, np.int64).ravel()
    n = int(inl.size)
    dof = chi2_dof(n)
    chi2: float | None = None
    spread: float | None = None
    if n >= 3:
        c = np.asarray(cov, np.float64)[inl]
        if np.all(np.isfinite(c)):
            xi, ui = np.asarray(xyz, np.float64)[inl], np.asarray(uv, np.float64)[inl]
            try:
                chi2, Rm, tm = min_residual_chi2(xi, ui, c, K, np.asarray(R), np.asarray(t))
                spread = pose_spread(xyz, Rm, pose_covariance(xi, ui, K, Rm, tm, cov=c, weighted=True))
            except ValueError:  # a covariance that is not positive definite: no test
                chi2, spread = None, None
    return {
        "chi2": chi2,
        "dof": dof,
        "p_value": None if chi2 is None else chi2_p_value(chi2, dof),
        "n_inliers": n,
        "inlier_fraction": inlier_fraction(n, n_used),
        "localizer_score": None if localizer_score is None else float(localizer_score),
        "pose_spread": spread,
    }


STAT_KEYS = ("chi2", "dof", "p_value", "n_inliers", "inlier_fraction", "localizer_score", "pose_spread")


def stats_of(confidence: dict) -> dict | None:
    """The `pose_statistics` dict back from a `confidence` object (None when it has no pose), to decide again
    with other parameters."""
    if confidence.get("n_inliers") is None:
        return None
    return {k: confidence[k] for k in STAT_KEYS}


def decide(
    stats: dict | None, params: dict | None, found: bool = True, false_alarm: float | None = None
) -> dict:
    """The `confidence` object of the predict result from one pose's statistics (None: no pose) and the fitted
    parameters (None: the unfitted χ² test at `false_alarm`, default 5 %):
    {"chi2", "dof", "p_value", "n_inliers", "inlier_fraction", "localizer_score", "pose_spread", "score",
    "valid", "threshold", "reasons", "fitted"}."""
    fa = float(
        false_alarm if false_alarm is not None else (params or {}).get("false_alarm", DEFAULT_FALSE_ALARM)
    )
    threshold = float(params["threshold"]) if params else fa
    out: dict = {k: None for k in STAT_KEYS}
    out.update(
        {"score": None, "valid": False, "threshold": threshold, "reasons": [], "fitted": params is not None}
    )
    if stats is not None:
        out.update({k: stats[k] for k in STAT_KEYS})
    if not found:
        out["reasons"].append("object not found")
        return out
    if stats is None:
        out["reasons"].append("no pose")
        return out
    score = score_of(stats, params)
    out["score"] = score
    reasons = []
    n_min = int((params or {}).get("min_inliers", MIN_INLIERS))
    if stats["n_inliers"] < n_min:
        reasons.append(f"too few inliers ({stats['n_inliers']} < {n_min})")
    terms = (params or {}).get("term_thresholds") or {"p_value": fa}
    p = stats["p_value"]
    if p is not None and p < terms.get("p_value", -1.0):
        reasons.append(
            f"residuals inconsistent with the covariances (chi2 {stats['chi2']:.1f} on {stats['dof']} dof, "
            f"p {p:.2g})"
        )
    if stats["inlier_fraction"] < terms.get("inlier_fraction", -1.0):
        reasons.append(f"few inliers (fraction {stats['inlier_fraction']:.2f})")
    loc = stats["localizer_score"]
    if loc is not None and loc < terms.get("localizer_score", -1.0):
        reasons.append(f"weak localiser score ({loc:.2f})")
    sp = stats.get("pose_spread")
    if sp is not None and sp > terms.get("pose_spread", math.inf):
        reasons.append(f"pose uncertain (predicted spread {sp:.3f} of the keypoints' diameter)")
    if score < threshold and not reasons:
        reasons.append(f"score {score:.3g} below the threshold {threshold:.3g}")
    out["valid"] = bool(stats["n_inliers"] >= n_min and score >= threshold)
    # reasons explain a refusal only: the decision is the combined score's, one weak term does not refuse a pose
    out["reasons"] = [] if out["valid"] else reasons
    return out
