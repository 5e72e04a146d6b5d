"""Evaluation of Convert runs on a BOP dataset: per-target metrics and aggregates, as plain JSON.

Every number comes from the scoring library (pose_error, keypoint_error, recall); this module only selects the
inputs, stacks frames and lays the results out as a dict (metrics.json). Presentation is not here: report.md
and the plots are clients/evaluate_report.py's. One *run* is one (model, covariance method, PnP spec); a
report can hold several runs side by side (the thesis compared PnP methods, PK-ROKED networks and covariance
methods).

Per target (one GT object instance of one image; the first GT instance of the target object):
- pose errors, when PnP succeeded: ADD, ADI, BOP "ad" (ADI for symmetric objects, else ADD), RE (deg), TE,
  proj (px), MSSD, MSPD (px), the thesis's ACPD and MCPD (= MSSD), IoU of the silhouettes (when the model has
  faces), RPErr (px, keyloc's definition), DREAM's keypoint ADD over the keypoints PnP used, and the NEES of
  cov6 against the GT pose (a consistent cov6 gives 6 on average);
- keypoint errors: GT keypoints are the 3D keypoints projected with the GT pose (exact: renders are pinhole);
  visibility codes come from the dataset's scene_kp.json when its keypoint set is the one evaluated.

Aggregates: mean and median of every pose error over the successful targets, recall (failures count as misses)
at the standard thresholds, BOP'19 AR (MSSD, MSPD, and VSD where the dataset has depth), thesis PCK (0.05 of
the bbox_obj diagonal; in-frame and visible), PCK@c (c = 0..20 px), DREAM's PCK AUC and ADD AUC (keypoint
and model-point versions, labelled), mean OKS, AP@0.5 over OKS / PCK / IoU (keyloc's reading), and
precision@s (chi2 and erf variants) with the ideal curves, and the pose confidence (confidence.py): the rate
at which wrong poses (ADD(-S) ≥ 0.1 d) are flagged and correct ones kept at the model's threshold, its ROC
curve over the score threshold, and, for images without the object (`Run.absent`), how many are flagged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from keyloc.convert import confidence as conf
from keyloc.convert.refine import nees as pose_nees
from keyloc.formats.bop_csv import BopEstimate
from keyloc.pixels import MM_PER_M
from keyloc.plain_json import json_ready
from keyloc.score import keypoint_error as ke
from keyloc.score import pose_error as pe
from keyloc.score.recall import BopScene, GtInstance, Model, average_recall

ADD_CURVE_MM = np.arange(0.0, 100.5, 0.5)  # ADD accuracy plot: thresholds 0..100 mm


@dataclass
class TargetRecord:
    """What one run produced for one target, with the GT needed to score it."""

    scene_id: int
    im_id: int
    obj_id: int
    gt_id: int
    K: np.ndarray
    width: int
    height: int
    R_gt: np.ndarray
    t_gt: np.ndarray  # m
    uv_gt: np.ndarray  # [K, 2] projected GT keypoints
    vis: np.ndarray | None  # [K] keyloc vis codes, or None
    bbox_obj: np.ndarray  # [4] x, y, w, h
    px_count_all: float  # GT object area, px²
    uv_pred: np.ndarray  # [K, 2]
    cov_pred: np.ndarray  # [K, 2, 2]
    score: np.ndarray  # [K]
    used: np.ndarray  # [K] bool, kept for PnP
    pose: dict  # the predict result's pose
    time_s: float = -1.0
    overlay_path: str | None = None
    box_pred: np.ndarray | None = None  # the crop box the keypoints came from (x_min, y_min, x_max, y_max)
    found: bool = True  # False: the localiser found no object (no keypoints, no pose)
    localizer_score: float | None = None
    confidence: dict | None = None  # the predict result's `confidence` (confidence.decide)

    @property
    def success(self) -> bool:
        return bool(self.pose.get("success"))

    def Rt(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.pose["R"], np.float64), np.asarray(self.pose["t"], np.float64)

    def bop_score(self) -> float:
        """Confidence for the BOP CSV: mean score of the keypoints PnP used (0 when none)."""
        return float(self.score[self.used].mean()) if self.used.any() else 0.0


@dataclass
class ObjectModel:
    """An object for scoring: the scoring library's Model plus whether it is symmetric."""

    model: Model
    symmetric: bool
    kp3d: np.ndarray  # [K, 3] m
    faces_for_iou: np.ndarray | None = None
    vertices_for_iou: np.ndarray | None = None


@dataclass
class Run:
    label: str
    config: dict
    records: list[TargetRecord] = field(default_factory=list)
    absent: list[dict] = field(default_factory=list)  # `confidence` of each image without the object


# ---------------------------------------------------------------------------------------------- per target


def _f(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


POSE_METRIC_KEYS = (
    "add_m",
    "adi_m",
    "ad_m",
    "re_deg",
    "te_m",
    "proj_px",
    "mssd_m",
    "mspd_px",
    "acpd_m",
    "mcpd_m",
    "iou",
    "rperr_px",
    "add_kp_m",
    "nees",
)  # the per-target pose errors: None where PnP found no pose


def target_metrics(rec: TargetRecord, obj: ObjectModel) -> dict:
    """Every per-target metric (metres, degrees, pixels) as plain JSON."""
    out: dict = {
        "scene_id": rec.scene_id,
        "im_id": rec.im_id,
        "obj_id": rec.obj_id,
        "gt_id": rec.gt_id,
        "success": rec.success,
        "pnp_method": rec.pose.get("method"),
        "n_used": int(rec.used.sum()),
        "n_inliers": len(rec.pose.get("inliers") or []),
        "reproj_err_px": _f(rec.pose.get("reproj_err_px")),
        "time_s": rec.time_s,
        "notes": rec.pose.get("notes") or [],
    }
    inside = ke.in_frame(rec.uv_gt, rec.width, rec.height)
    out.update(_keypoint_metrics(rec, inside))
    out["found"] = bool(rec.found)
    out["localizer_score"] = _f(rec.localizer_score)
    out.update(_box_metrics(rec))
    # every pose key is present (None) without a pose; metrics.json keeps this key order
    for k in POSE_METRIC_KEYS:
        out[k] = None
    out["confidence"] = (
        None
        if rec.confidence is None
        else {k: rec.confidence.get(k) for k in (*conf.STAT_KEYS, "score", "valid", "threshold", "reasons")}
    )
    if not rec.success:
        return out
    out.update(_pose_metrics(rec, obj, inside))
    return {k: (_f(v) if isinstance(v, float | np.floating) else v) for k, v in out.items()}


def _keypoint_metrics(rec: TargetRecord, inside: np.ndarray) -> dict:
    """Per-keypoint pixel errors and squared Mahalanobis distances; their in-frame mean, PCK, OKS and the
    mean score."""
    out: dict = {}
    err = ke.pixel_errors(rec.uv_pred, rec.uv_gt)
    out["kp_err_px"] = [_f(e) for e in err]
    out["kp_d2"] = _mahalanobis_d2(rec, len(err))
    out["kp_err_mean_px"] = (
        _f(err[inside].mean()) if inside.any() and np.isfinite(err[inside]).all() else None
    )
    pck = ke.pck_bbox(
        rec.uv_pred[None],
        rec.uv_gt[None],
        rec.bbox_obj[None],
        rec.width,
        rec.height,
        None if rec.vis is None else rec.vis[None],
    )
    out["pck"] = _f(pck["pck"])
    out["pck_visible"] = _f(pck["pck_visible"])
    out["oks"] = _f(ke.oks(rec.uv_pred, rec.uv_gt, rec.px_count_all, inside))
    out["mean_score"] = _f(rec.score.mean())
    return out


def _mahalanobis_d2(rec: TargetRecord, n: int) -> list:
    """Squared Mahalanobis distance of each keypoint's error under its predicted covariance (coverage by
    class); None where the error or covariance is not finite or the covariance is not positive definite."""
    d2 = [None] * n
    for j in range(n):
        e, c = rec.uv_pred[j] - rec.uv_gt[j], rec.cov_pred[j]
        if np.all(np.isfinite(e)) and np.all(np.isfinite(c)):
            det = c[0, 0] * c[1, 1] - c[0, 1] * c[1, 0]
            if det > 0 and c[0, 0] > 0:
                d2[j] = _f(
                    (c[1, 1] * e[0] ** 2 - (c[0, 1] + c[1, 0]) * e[0] * e[1] + c[0, 0] * e[1] ** 2) / det
                )
    return d2


def _box_metrics(rec: TargetRecord) -> dict:
    """The localiser's crop box against the GT bbox_obj: IoU, and whether its centre lies inside it."""
    out: dict = {"box_iou": None, "centre_inside": None}
    if rec.box_pred is not None and rec.bbox_obj[2] > 0:
        from keyloc.convert.crop import box_iou

        x, y, w, h = (float(v) for v in rec.bbox_obj)
        gt = np.array([x, y, x + w, y + h])
        b = np.asarray(rec.box_pred, np.float64)
        out["box_iou"] = box_iou(b, gt)
        cu, cv = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
        out["centre_inside"] = bool(gt[0] <= cu <= gt[2] and gt[1] <= cv <= gt[3])
    return out


def _pose_metrics(rec: TargetRecord, obj: ObjectModel, inside: np.ndarray) -> dict:
    """The pose errors of POSE_METRIC_KEYS for a record with a pose (nees only where the pose has a cov6)."""
    m = obj.model
    out: dict = {}
    R, t = rec.Rt()
    Rg, tg = rec.R_gt, rec.t_gt
    out["add_m"] = pe.add(R, t, Rg, tg, m.pts)
    out["adi_m"] = pe.adi(R, t, Rg, tg, m.pts)
    out["ad_m"] = out["adi_m"] if obj.symmetric else out["add_m"]
    out["re_deg"] = pe.re(R, Rg)
    out["te_m"] = pe.te(t, tg)
    out["proj_px"] = pe.proj(R, t, Rg, tg, rec.K, m.pts)
    out["mssd_m"] = pe.mssd(R, t, Rg, tg, m.pts, m.syms)
    out["mspd_px"] = pe.mspd(R, t, Rg, tg, rec.K, m.pts, m.syms)
    out["acpd_m"] = pe.acpd(R, t, Rg, tg, m.pts, m.syms)
    out["mcpd_m"] = pe.mcpd(R, t, Rg, tg, m.pts, m.syms)
    if obj.faces_for_iou is not None:
        out["iou"] = pe.iou_silhouette(R, t, Rg, tg, rec.K, obj.vertices_for_iou, obj.faces_for_iou)
    out["rperr_px"] = _f(ke.rperr(R, t, rec.K, obj.kp3d, rec.uv_gt, inside))
    used_by_pnp = np.zeros(len(obj.kp3d), bool)
    used_by_pnp[np.asarray(rec.pose.get("inliers") or [], int)] = True
    out["add_kp_m"] = _f(ke.add_keypoints(R, t, Rg, tg, obj.kp3d, used_by_pnp)) if used_by_pnp.any() else None
    cov6 = rec.pose.get("cov6")
    if cov6 is not None:
        try:
            out["nees"] = _f(pose_nees(R, t, Rg, tg, np.asarray(cov6, np.float64)))
        except np.linalg.LinAlgError:
            out["nees"] = None
    return out


# ---------------------------------------------------------------------------------------------- aggregates


def _stats(values: list) -> dict:
    v = np.array([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return {"mean": None, "median": None, "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "n": int(v.size)}


def _by_size(records: list[TargetRecord]) -> dict[tuple[int, int], list[TargetRecord]]:
    groups: dict[tuple[int, int], list[TargetRecord]] = {}
    for r in records:
        groups.setdefault((r.width, r.height), []).append(r)
    return groups


def keypoint_aggregates(records: list[TargetRecord]) -> dict:
    """Keypoint metrics over all targets. Frames are stacked per image size and the library is called once per
    size; sizes are merged weighted by their in-frame keypoint counts (all the metrics are ratios of counts)."""
    pck_num = pck_den = vis_num = vis_den = 0.0
    has_vis = all(r.vis is not None for r in records)
    at_c = np.zeros(len(ke.PCK_AT_PX))
    prec = {"chi2": np.zeros(len(ke.PRECISION_S)), "erf": np.zeros(len(ke.PRECISION_S))}
    auc_num = 0.0
    n_in_total = 0
    dream_counts: dict = {}
    for (w, h), group in _by_size(records).items():
        uv_p = np.stack([r.uv_pred for r in group])
        uv_g = np.stack([r.uv_gt for r in group])
        cov = np.stack([r.cov_pred for r in group])
        bbox = np.stack([r.bbox_obj for r in group])
        vis = np.stack([r.vis for r in group]) if has_vis else None
        p = ke.pck_bbox(uv_p, uv_g, bbox, w, h, vis)
        n_in = p["n_inframe"]
        if n_in:
            pck_num += p["pck"] * n_in
            pck_den += n_in
            at_c += ke.pck_at_thresholds(uv_p, uv_g, w, h) * n_in
            for variant in prec:
                prec[variant] += ke.precision_at_s(uv_p, cov, uv_g, w, h, variant=variant) * n_in
        if has_vis and p["n_visible"]:
            vis_num += p["pck_visible"] * p["n_visible"]
            vis_den += p["n_visible"]
        d = ke.dream_pck_auc(uv_p.reshape(-1, 2), uv_g.reshape(-1, 2), w, h)
        auc_num += (d["l2_error_auc"] or 0.0) * d["num_gt_inframe"]
        n_in_total += d["num_gt_inframe"]
        for k in ("num_gt_inframe", "num_found_gt_inframe", "num_missing_gt_inframe", "num_gt_outframe"):
            dream_counts[k] = dream_counts.get(k, 0) + d[k]
    out = {
        "pck_bbox005": pck_num / pck_den if pck_den else None,
        "pck_bbox005_visible": (vis_num / vis_den if vis_den else None) if has_vis else None,
        "n_inframe": int(pck_den),
        "n_visible": int(vis_den) if has_vis else None,
        "pck_at_c": {"c_px": ke.PCK_AT_PX.tolist(), "pck": (at_c / pck_den).tolist() if pck_den else None},
        "precision_at_s": {
            "s": ke.PRECISION_S.tolist(),
            "chi2": (prec["chi2"] / pck_den).tolist() if pck_den else None,
            "erf": (prec["erf"] / pck_den).tolist() if pck_den else None,
            "ideal_chi2": ke.ideal_precision_chi2(ke.PRECISION_S).tolist(),
            "ideal_erf": ke.ideal_precision_erf(ke.PRECISION_S).tolist(),
        },
        "dream_pck_auc": auc_num / n_in_total if n_in_total else None,
        "dream_counts": dream_counts,
    }
    return out


def pose_aggregates(
    records: list[TargetRecord], per_target: list[dict], objects: dict[int, ObjectModel]
) -> dict:
    n = len(records)
    succ = [m for m in per_target if m["success"]]
    stats = {k: _stats([m[k] for m in succ]) for k in (*POSE_METRIC_KEYS, "reproj_err_px")}

    def recall(pred) -> float:
        return sum(1 for m in per_target if m["success"] and pred(m)) / n if n else float("nan")

    def diam(m) -> float:
        return objects[m["obj_id"]].model.diameter

    rec = {
        "ad_0.1d": recall(lambda m: pe.bop_correct(m["ad_m"], diam(m))),
        "add_0.1d": recall(lambda m: pe.bop_correct(m["add_m"], diam(m))),
        "adi_0.1d": recall(lambda m: pe.bop_correct(m["adi_m"], diam(m))),
        "proj_5px": recall(lambda m: m["proj_px"] < 5.0),
        "5deg_5cm": recall(lambda m: m["re_deg"] < 5.0 and m["te_m"] < 0.05),
        "2deg_2cm": recall(lambda m: m["re_deg"] < 2.0 and m["te_m"] < 0.02),
        "mssd_0.1d": recall(lambda m: m["mssd_m"] < 0.1 * diam(m)),
    }
    # DREAM ADD AUC: keypoint version (DREAM) and model-point version (DOPE/PoseCNN), PnP failures as NaN
    n_strict = np.array([int(ke.in_frame_strict(r.uv_gt, r.width, r.height).sum()) for r in records])
    add_kp = np.array([m["add_kp_m"] if m["add_kp_m"] is not None else np.nan for m in per_target], float)
    add_pts = np.array([m["add_m"] if m["add_m"] is not None else np.nan for m in per_target], float)
    ious = np.array([m["iou"] if m["iou"] is not None else np.nan for m in per_target], float)
    oks_v = np.array([m["oks"] if m["oks"] is not None else np.nan for m in per_target], float)
    pck_v = np.array([m["pck"] if m["pck"] is not None else np.nan for m in per_target], float)
    scores = np.array([m["mean_score"] if m["mean_score"] is not None else np.nan for m in per_target], float)
    add_curve = [
        float(np.sum(np.isfinite(add_pts) & (add_pts <= th / MM_PER_M)) / n) if n else None
        for th in ADD_CURVE_MM
    ]
    ious_box = [m["box_iou"] for m in per_target if m.get("box_iou") is not None]
    inside = [m["centre_inside"] for m in per_target if m.get("centre_inside") is not None]
    localizer = {
        "found_rate": sum(1 for m in per_target if m.get("found", True)) / n if n else None,
        "box_iou": _stats(ious_box),
        "centre_inside_rate": float(np.mean(inside)) if inside else None,
        "n_boxes": len(ious_box),
    }
    return {
        "n_targets": n,
        "n_success": len(succ),
        "success_rate": len(succ) / n if n else None,
        "localizer": localizer,
        "errors": stats,
        "recall": rec,
        "dream_add_auc_keypoints": ke.dream_add_auc(add_kp, n_strict),
        "dream_add_auc_model_points": ke.dream_add_auc(add_pts, n_strict),
        "oks_mean": float(np.nanmean(oks_v)) if np.isfinite(oks_v).any() else None,
        "ap50": {
            "oks": ke.ap_at(oks_v, scores, 0.5),
            "pck": ke.ap_at(pck_v, scores, 0.5),
            "iou": ke.ap_at(ious, scores, 0.5) if np.isfinite(ious).any() else None,
        },
        "add_accuracy_curve": {"threshold_mm": ADD_CURVE_MM.tolist(), "accuracy": add_curve},
    }


def pose_correct(rec: TargetRecord, obj: ObjectModel) -> bool:
    """ADD(-S) < 0.1 d: ADI for symmetric objects, else ADD (BOP's "ad"); False without a pose."""
    if not rec.success:
        return False
    R, t = rec.Rt()
    f = pe.adi if obj.symmetric else pe.add
    return bool(pe.bop_correct(f(R, t, rec.R_gt, rec.t_gt, obj.model.pts), obj.model.diameter))


def redecide(run: Run, params: dict | None) -> None:
    """Decide every record's (and absent image's) confidence again with other parameters (after fitting)."""
    for r in run.records:
        if r.confidence is not None:
            r.confidence = conf.decide(conf.stats_of(r.confidence), params, found=r.found)
    run.absent = [
        {**conf.decide(conf.stats_of(a), params, found=a.get("found", True)), "found": a.get("found", True)}
        for a in run.absent
    ]


def confidence_aggregates(run: Run, objects: dict[int, ObjectModel]) -> dict:
    """The pose confidence over a run (module doc). Correct: a pose with ADD(-S) < 0.1 d; wrong: a pose with
    ADD(-S) ≥ 0.1 d; no pose: PnP or the localiser found none (always flagged, counted apart). The ROC sweeps
    the score threshold τ of the rule "flag when below the inlier floor or s < τ" over the poses."""
    recs = [r for r in run.records if r.confidence is not None]
    if not recs:
        return {"available": False}
    first = recs[0].confidence
    with_pose = [r for r in recs if r.success and r.confidence.get("score") is not None]
    correct = np.array([pose_correct(r, objects[r.obj_id]) for r in with_pose], bool)
    valid = np.array([bool(r.confidence["valid"]) for r in with_pose], bool)
    scores = np.array([float(r.confidence["score"]) for r in with_pose], np.float64)
    # refused whatever the score: under the inlier floor
    refused = np.array([int(r.confidence["n_inliers"]) < conf.MIN_INLIERS for r in with_pose], bool)
    n_c, n_w = int(correct.sum()), int((~correct).sum())
    no_pose = [r for r in recs if not (r.success and r.confidence.get("score") is not None)]
    out: dict = {
        "available": True,
        "fitted": bool(first.get("fitted")),
        "threshold": first.get("threshold"),
        "n_correct": n_c,
        "n_wrong": n_w,
        "n_no_pose": len(no_pose),
        "correct_kept": float(valid[correct].mean()) if n_c else None,
        "false_alarm": float((~valid[correct]).mean()) if n_c else None,
        "wrong_flagged": float((~valid[~correct]).mean()) if n_w else None,
        "no_pose_flagged": float(np.mean([not r.confidence["valid"] for r in no_pose])) if no_pose else None,
        "wrong_or_no_pose_flagged": (
            float(
                (np.sum(~valid[~correct]) + sum(not r.confidence["valid"] for r in no_pose))
                / (n_w + len(no_pose))
            )
            if n_w + len(no_pose)
            else None
        ),
    }
    out["roc"] = conf.roc_curve(scores, correct, refused)
    if run.absent:
        found = np.array([bool(a.get("found", True)) for a in run.absent])
        flagged = np.array([not a["valid"] for a in run.absent])
        out["absent"] = {
            "n_images": len(run.absent),
            "flagged": float(flagged.mean()),
            "not_found": float((~found).mean()),
        }
    return out


def bop_estimates(records: list[TargetRecord]) -> list[BopEstimate]:
    return [
        BopEstimate(r.scene_id, r.im_id, r.obj_id, r.bop_score(), r.Rt()[0], r.Rt()[1], r.time_s)
        for r in records
        if r.success
    ]


def bop_ar(
    records: list[TargetRecord],
    targets: list[dict],
    scenes: dict[int, BopScene],
    objects: dict[int, ObjectModel],
    depth_loader=None,
) -> dict:
    models = {o: obj.model for o, obj in objects.items()}
    return average_recall(bop_estimates(records), targets, scenes, models, depth_loader=depth_loader)


def aggregate(
    run: Run,
    objects: dict[int, ObjectModel],
    targets: list[dict],
    scenes: dict[int, BopScene],
    depth_loader=None,
) -> dict:
    per_target = [target_metrics(r, objects[r.obj_id]) for r in run.records]
    agg = pose_aggregates(run.records, per_target, objects)
    agg["keypoints"] = keypoint_aggregates(run.records)
    agg["confidence"] = confidence_aggregates(run, objects)
    agg["bop19"] = bop_ar(run.records, targets, scenes, objects, depth_loader)
    times = [r.time_s for r in run.records if r.time_s >= 0]
    agg["time_s"] = _stats(times)
    return {"config": run.config, "aggregate": agg, "per_target": per_target}


def scenes_from_records(records: list[TargetRecord], gt: dict[tuple[int, int], list[GtInstance]]) -> dict:
    """BopScene objects (recall.py) for the scenes of the records; gt maps (scene_id, im_id) to its GT list."""
    scenes: dict[int, BopScene] = {}
    for r in records:
        s = scenes.setdefault(r.scene_id, BopScene(gt={}, K={}, width=r.width, height=r.height))
        s.gt[r.im_id] = gt[(r.scene_id, r.im_id)]
        s.K[r.im_id] = r.K
    return scenes


# ---------------------------------------------------------------------------------------------- JSON


def clean_json(o):
    """Plain JSON: numpy scalars and arrays to Python, NaN and inf to null (JSON has neither)."""
    return json_ready(o, finite=True)
