"""Keypoint metrics: PCK (thesis and PK-ROKED), DREAM's AUCs, OKS, AP@0.5, precision@s and RPErr.

Conventions: pixel (u, v) = (column, row), integer coordinates are pixel centres. Keypoint arrays are
[..., K, 2] float64; a missed detection is NaN (DREAM's "< -999 in both coordinates" is read as a miss too).
Errors are Euclidean pixel distances; a miss has infinite error, so it fails every threshold and it stays in
every denominator that counts in-frame GT keypoints.

"In frame" follows DREAM's keypoint_metrics: 0 ≤ u ≤ W and 0 ≤ v ≤ H (inclusive). DREAM's PnP count of
usable frames uses the strict test 0 < u < W, 0 < v < H (`in_frame_strict`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf

from keyloc.score.pose_error import add as _add
from keyloc.score.pose_error import project_pts

_trapz = getattr(np, "trapezoid", None) or np.trapz  # numpy ≥ 2 renamed trapz

PCK_BBOX_FRACTION = 0.05
PCK_AT_PX = np.arange(0, 21)  # PK-ROKED Fig. 3: c = 0..20 px
PRECISION_S = np.arange(1, 13) * 0.25  # PK-ROKED Fig. 4: s = 0.25..3
OKS_SIGMA = 0.05


def is_detected(uv_pred: np.ndarray) -> np.ndarray:
    """[...] bool: the prediction exists (finite, and not DREAM's −999 sentinel in both coordinates)."""
    uv = np.asarray(uv_pred, np.float64)
    finite = np.all(np.isfinite(uv), axis=-1)
    sentinel = (uv[..., 0] < -999.0) & (uv[..., 1] < -999.0)
    return finite & ~sentinel


def in_frame(uv_gt: np.ndarray, width: int, height: int) -> np.ndarray:
    """[...] bool: DREAM's in-frame test 0 ≤ u ≤ W and 0 ≤ v ≤ H."""
    uv = np.asarray(uv_gt, np.float64)
    return (uv[..., 0] >= 0.0) & (uv[..., 0] <= width) & (uv[..., 1] >= 0.0) & (uv[..., 1] <= height)


def in_frame_strict(uv_gt: np.ndarray, width: int, height: int) -> np.ndarray:
    """[...] bool: DREAM's test for PnP-usable keypoints, 0 < u < W and 0 < v < H."""
    uv = np.asarray(uv_gt, np.float64)
    return (uv[..., 0] > 0.0) & (uv[..., 0] < width) & (uv[..., 1] > 0.0) & (uv[..., 1] < height)


def pixel_errors(uv_pred: np.ndarray, uv_gt: np.ndarray) -> np.ndarray:
    """[...] ‖uv_pred − uv_gt‖ in px; +inf for a missed detection."""
    d = np.linalg.norm(np.asarray(uv_pred, np.float64) - np.asarray(uv_gt, np.float64), axis=-1)
    return np.where(is_detected(uv_pred), d, np.inf)


def pck_bbox(
    uv_pred: np.ndarray,
    uv_gt: np.ndarray,
    bbox_obj: np.ndarray,
    width: int,
    height: int,
    vis: np.ndarray | None = None,
    fraction: float = PCK_BBOX_FRACTION,
) -> dict:
    """Thesis PCK: a keypoint is correct when ‖e‖ ≤ fraction·√(w² + h²) of its frame's `bbox_obj` (x, y, w, h;
    the full, unoccluded box).

    uv_pred, uv_gt [F, K, 2]; bbox_obj [F, 4]; vis [F, K] keyloc vis codes (3 = visible) or None.
    - `pck`: over all in-frame GT keypoints, occluded ones included (as DREAM counts them); misses fail.
    - `pck_visible`: the same over in-frame keypoints with vis == 3 (None without vis).
    """
    uv_gt = np.asarray(uv_gt, np.float64)
    bbox = np.asarray(bbox_obj, np.float64).reshape(-1, 4)
    thr = fraction * np.hypot(bbox[:, 2], bbox[:, 3])
    ok = pixel_errors(uv_pred, uv_gt) <= thr[:, None]
    inside = in_frame(uv_gt, width, height)
    n = int(inside.sum())
    out = {
        "pck": float(ok[inside].mean()) if n else float("nan"),
        "n_inframe": n,
        "threshold_px": thr.tolist(),
        "pck_visible": None,
        "n_visible": None,
    }
    if vis is not None:
        vmask = inside & (np.asarray(vis) == 3)
        nv = int(vmask.sum())
        out["pck_visible"] = float(ok[vmask].mean()) if nv else float("nan")
        out["n_visible"] = nv
    return out


def pck_at_thresholds(
    uv_pred: np.ndarray, uv_gt: np.ndarray, width: int, height: int, thresholds_px=PCK_AT_PX
) -> np.ndarray:
    """PCK@c (PK-ROKED Fig. 3): for each c, the fraction of in-frame GT keypoints with ‖e‖ ≤ c px
    (misses count as failures). Returns [len(thresholds)] floats (NaN if no keypoint is in frame)."""
    inside = in_frame(uv_gt, width, height)
    err = pixel_errors(uv_pred, uv_gt)[inside]
    if err.size == 0:
        return np.full(len(thresholds_px), np.nan)
    return np.array([(err <= c).mean() for c in thresholds_px], dtype=np.float64)


def dream_pck_auc(
    uv_pred: np.ndarray, uv_gt: np.ndarray, width: int, height: int, auc_threshold_px: float = 20.0
) -> dict:
    """DREAM's keypoint AUC (NVlabs/DREAM dream/analysis.py, keypoint_metrics), reproduced exactly:

    in-frame GT: 0 ≤ u ≤ W, 0 ≤ v ≤ H; thresholds x = arange(0, 20, 0.01); count(x) = #found in-frame
    keypoints with ‖e‖ < x (strict); AUC = trapz(count, dx=0.01) / 20 / N_inframe, so misses lower it.
    A perfect detector gets 0.99925, not 1: count(0) = 0 because the test is strict, and the trapezoid
    over the first step contributes half an interval (1 − 0.5·0.01/20).
    """
    uv_pred = np.asarray(uv_pred, np.float64).reshape(-1, 2)
    uv_gt = np.asarray(uv_gt, np.float64).reshape(-1, 2)
    inside = in_frame(uv_gt, width, height)
    found = is_detected(uv_pred)
    n_in = int(inside.sum())
    l2 = np.linalg.norm(uv_pred[inside & found] - uv_gt[inside & found], axis=1)
    out = {
        "num_gt_inframe": n_in,
        "num_gt_outframe": int((~inside).sum()),
        "num_found_gt_inframe": int((inside & found).sum()),
        "num_missing_gt_inframe": int((inside & ~found).sum()),
        "num_found_gt_outframe": int((~inside & found).sum()),
        "num_missing_gt_outframe": int((~inside & ~found).sum()),
        "l2_error_mean_px": None,
        "l2_error_median_px": None,
        "l2_error_std_px": None,
        "l2_error_auc": None,
        "l2_error_auc_thresh_px": auc_threshold_px,
    }
    if l2.size:
        delta = 0.01
        xs = np.arange(0, auc_threshold_px, delta)
        l2s = np.sort(l2)
        counts = np.searchsorted(l2s, xs, side="left")  # = #(l2 < x)
        out.update(
            l2_error_mean_px=float(l2.mean()),
            l2_error_median_px=float(np.median(l2)),
            l2_error_std_px=float(np.std(l2)),
            l2_error_auc=float(_trapz(counts, dx=delta) / float(auc_threshold_px) / float(n_in)),
        )
    return out


def dream_add_auc(
    add_m: np.ndarray,
    n_inframe_strict: np.ndarray,
    add_auc_threshold_m: float = 0.1,
    min_inframe: int = 4,
) -> dict:
    """DREAM's ADD AUC (dream/analysis.py, pnp_metrics), reproduced exactly.

    add_m [F]: per-frame ADD in metres, NaN (or ≤ −999) where PnP failed; n_inframe_strict [F]: GT keypoints
    strictly inside the image. thresholds x = arange(0, 0.1, 1e-5); count(x) = #(successful frames with
    ADD ≤ x) / #(frames with ≥ 4 strictly in-frame GT keypoints); AUC = trapz(count, dx=1e-5) / 0.1.
    PnP failures are misses. As in DREAM, the numerator counts every successful frame, the denominator only
    frames with enough in-frame keypoints. A perfect estimator gets 0.9999 (trapz over 10^4 points spans
    0.1 − 1e-5).
    """
    add_m = np.asarray(add_m, np.float64).reshape(-1)
    n_in = np.asarray(n_inframe_strict).reshape(-1)
    found = np.isfinite(add_m) & (add_m > -999.0)
    add_found = np.sort(add_m[found])
    n_possible = int((n_in >= min_inframe).sum())
    out = {
        "num_pnp_found": int(found.sum()),
        "num_pnp_possible": n_possible,
        "num_pnp_not_found": n_possible - int(found.sum()),
        "add_mean": float(add_found.mean()) if add_found.size else None,
        "add_median": float(np.median(add_found)) if add_found.size else None,
        "add_std": float(np.std(add_found)) if add_found.size else None,
        "add_auc": None,
        "add_auc_thresh": add_auc_threshold_m,
    }
    if n_possible:
        delta = 1e-5
        xs = np.arange(0.0, add_auc_threshold_m, delta)
        counts = np.searchsorted(add_found, xs, side="right") / float(n_possible)  # = #(ADD ≤ x) / n
        out["add_auc"] = float(_trapz(counts, dx=delta) / float(add_auc_threshold_m))
    return out


def add_keypoints(
    R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, kp3d: np.ndarray, used: np.ndarray
) -> float:
    """DREAM's ADD: ADD over the 3-D keypoints that PnP used (`used` [K] bool), in metres.
    (The DOPE/PoseCNN ADD is pose_error.add over the model points; report both, labelled.)"""
    return _add(R_e, t_e, R_g, t_g, np.asarray(kp3d, np.float64)[np.asarray(used, bool)])


def oks(
    uv_pred: np.ndarray,
    uv_gt: np.ndarray,
    area_px2: float,
    labelled: np.ndarray,
    sigmas: float | np.ndarray = OKS_SIGMA,
) -> float:
    """Object keypoint similarity (COCO's definition, cocoeval.computeOks):

        OKS = Σᵢ exp(−dᵢ² / (2·s²·kᵢ²))·[vᵢ] / Σᵢ [vᵢ],   kᵢ = 2σᵢ, s² = GT object area in px² (px_count_all)

    uv_pred, uv_gt [K, 2]; labelled [K] bool (vᵢ > 0: the GT keypoint is annotated, e.g. in frame);
    σᵢ = 0.05 unless given. A miss contributes 0. NaN when no keypoint is labelled. The thesis's scale term
    has no unit, so its OKS values are not comparable with these.
    """
    lab = np.asarray(labelled, bool).reshape(-1)
    if not lab.any():
        return float("nan")
    k = 2.0 * np.broadcast_to(np.asarray(sigmas, np.float64), lab.shape)
    d2 = pixel_errors(uv_pred, uv_gt).reshape(-1) ** 2
    e = d2 / (k**2) / (float(area_px2) + np.spacing(1)) / 2.0
    return float(np.exp(-e)[lab].sum() / lab.sum())


def average_precision_101(scores: np.ndarray, is_tp: np.ndarray, n_positives: int) -> float:
    """COCO's 101-point interpolated AP (cocoeval.accumulate): detections ranked by descending score
    (stable), recall = cumTP / n_positives, precision = cumTP / rank, precision made non-increasing from the
    right, then sampled at recall r ∈ {0, 0.01, …, 1} (first rank with recall ≥ r; 0 beyond the last) and
    averaged."""
    scores = np.asarray(scores, np.float64).reshape(-1)
    is_tp = np.asarray(is_tp, bool).reshape(-1)
    if n_positives <= 0:
        return float("nan")
    order = np.argsort(-scores, kind="mergesort")
    tp = np.cumsum(is_tp[order]).astype(np.float64)
    fp = np.cumsum(~is_tp[order]).astype(np.float64)
    rc = tp / n_positives
    pr = tp / (fp + tp + np.spacing(1))
    pr = np.maximum.accumulate(pr[::-1])[::-1] if pr.size else pr
    rec_thrs = np.linspace(0.0, 1.0, 101)
    inds = np.searchsorted(rc, rec_thrs, side="left")
    q = np.zeros(101)
    valid = inds < len(pr)
    q[valid] = pr[inds[valid]]
    return float(q.mean())


def ap_at(metric: np.ndarray, scores: np.ndarray, threshold: float = 0.5) -> float:
    """AP at 0.5 — keyloc's reading of the thesis's Table 5.6, which leaves it undefined.

    Per frame, `metric` is OKS, PCK or IoU (NaN where the method returned nothing) and `scores` its mean
    keypoint score. A frame is a true positive when metric ≥ threshold; every frame holds one GT object
    (n_positives = number of frames); frames are ranked by score and AP is COCO's 101-point AP.
    """
    metric = np.asarray(metric, np.float64).reshape(-1)
    scores = np.asarray(scores, np.float64).reshape(-1)
    has = np.isfinite(metric) & np.isfinite(scores)
    return average_precision_101(scores[has], metric[has] >= threshold, len(metric))


def mahalanobis(uv_pred: np.ndarray, cov: np.ndarray, uv_gt: np.ndarray) -> np.ndarray:
    """[N] √(eᵀ Σ⁻¹ e), e = uv_pred − uv_gt, Σ the predicted 2x2 covariance (px²). +inf for a miss or a
    covariance that is not positive definite."""
    uv_pred = np.asarray(uv_pred, np.float64).reshape(-1, 2)
    e = uv_pred - np.asarray(uv_gt, np.float64).reshape(-1, 2)
    S = np.asarray(cov, np.float64).reshape(-1, 2, 2)
    a, b, c = S[:, 0, 0], 0.5 * (S[:, 0, 1] + S[:, 1, 0]), S[:, 1, 1]
    det = a * c - b * b
    pd = (a > 0) & (det > 0) & np.isfinite(det)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (c * e[:, 0] ** 2 - 2 * b * e[:, 0] * e[:, 1] + a * e[:, 1] ** 2) / det
    out = np.sqrt(np.maximum(q, 0.0))
    return np.where(pd & is_detected(uv_pred), out, np.inf)


def ideal_precision_chi2(s: np.ndarray) -> np.ndarray:
    """Ideal precision@s of a calibrated 2-D Gaussian: P(χ²₂ ≤ s²) = 1 − exp(−s²/2)
    (0.118, 0.393, 0.865, 0.989 at s = 0.5, 1, 2, 3; the 68/95/99.7 % figures are one-dimensional)."""
    s = np.asarray(s, np.float64)
    return 1.0 - np.exp(-(s**2) / 2.0)


def ideal_precision_erf(s: np.ndarray) -> np.ndarray:
    """Ideal curve of the 'erf' variant (the paper's figure drawn literally): erf(s/√2)."""
    return erf(np.asarray(s, np.float64) / math.sqrt(2.0))


def erf_radius(s: np.ndarray) -> np.ndarray:
    """Mahalanobis radius whose 2-D coverage is erf(s/√2): √(χ²₂⁻¹(erf(s/√2))) = √(−2·ln(1 − erf(s/√2)))."""
    p = ideal_precision_erf(s)
    with np.errstate(divide="ignore"):
        return np.sqrt(-2.0 * np.log1p(-p))


def precision_at_s(
    uv_pred: np.ndarray,
    cov: np.ndarray,
    uv_gt: np.ndarray,
    width: int,
    height: int,
    s_values=PRECISION_S,
    variant: str = "chi2",
) -> np.ndarray:
    """precision@s (PK-ROKED Fig. 4): the fraction of in-frame GT keypoints whose prediction has Mahalanobis
    distance √(eᵀΣ⁻¹e) ≤ r(s); misses fail. variant "chi2": r = s, ideal 1 − exp(−s²/2);
    variant "erf": r = √(χ²₂⁻¹(erf(s/√2))), ideal erf(s/√2). Returns [len(s_values)] (NaN if none in frame)."""
    uv_gt = np.asarray(uv_gt, np.float64).reshape(-1, 2)
    inside = in_frame(uv_gt, width, height)
    d = mahalanobis(uv_pred, cov, uv_gt)[inside]
    s_values = np.asarray(s_values, np.float64)
    if variant == "chi2":
        radii = s_values
    elif variant == "erf":
        radii = erf_radius(s_values)
    else:
        raise ValueError(f"variant must be 'chi2' or 'erf', got {variant!r}")
    if d.size == 0:
        return np.full(len(s_values), np.nan)
    return np.array([(d <= r).mean() for r in radii], dtype=np.float64)


def rperr(
    R_e: np.ndarray,
    t_e: np.ndarray,
    K: np.ndarray,
    kp3d: np.ndarray,
    uv_gt: np.ndarray,
    mask: np.ndarray | None = None,
) -> float:
    """RPErr, keyloc's definition: mean over keypoints (where `mask`) of ‖uv_gt − π(K, R_e·X + t_e)‖ [px], the
    GT 2-D keypoints against the 3-D keypoints reprojected with the estimated pose. The thesis's formula
    has no usable unit; keyloc's values are pixels and are not comparable with the thesis's."""
    uv = project_pts(np.asarray(kp3d, np.float64), K, R_e, t_e)
    d = np.linalg.norm(uv - np.asarray(uv_gt, np.float64).reshape(-1, 2), axis=1)
    if mask is not None:
        d = d[np.asarray(mask, bool)]
    return float(d.mean()) if d.size else float("nan")
