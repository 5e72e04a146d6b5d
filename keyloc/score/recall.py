"""BOP'19 average recall (AR_MSSD, AR_MSPD, AR_VSD) as bop_toolkit's eval_bop19_pose.py computes it.

The pipeline is the official one, step by step (scripts/eval_calc_errors.py, eval_calc_scores.py,
bop_toolkit_lib/pose_matching.py, score.calc_localization_scores), in keyloc units (metres):

1. Targets (`test_targets_bop19.json`): (scene_id, im_id, obj_id, inst_count). For each target the top
   n_top estimates by score are kept (n_top = −1: inst_count; 0: all; else n), ties in file order.
2. Each kept estimate gets an error against every GT instance of its object in the image. bop_toolkit's
   shortcuts are applied: MSSD = inf when ‖t_e − t_g‖ ≥ diameter (bounding spheres apart); VSD = 1 for every
   τ when the bounding-sphere projections do not overlap. MSPD is always computed.
3. GT validity: visib_gt_min ≥ 0: a GT is valid when its object is a target and visib_fract ≥ visib_gt_min;
   visib_gt_min = −1 (BOP'19's setting): the inst_count most visible GT instances of each target object.
4. Errors are normalised: MSSD by the diameter, MSPD by 640 / image width. For every threshold θ (MSSD:
   0.05..0.50; MSPD: 5..50 px; VSD: θ = 0.05..0.50 for each τ = 0.05..0.50), estimates are matched greedily in
   order of decreasing score to the unmatched valid GT with the smallest error below θ (strictly).
5. recall(θ) = matched valid GTs / targets, targets = Σ_images min(n_top, #valid GT) (n_top > 0) or Σ #valid.
   AR_x = mean over θ (and τ). AR = mean(AR_VSD, AR_MSSD, AR_MSPD) when VSD is computed.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from keyloc.formats.bop_csv import BopEstimate
from keyloc.pixels import MM_PER_M
from keyloc.score import pose_error as pe

MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # fractions of the diameter
MSPD_THRESHOLDS = np.arange(5, 51, 5)  # px at 640 px image width
VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # fractions of the diameter (normalized_by_diameter)
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
VSD_DELTA_M = 0.015  # BOP's δ = 15 mm for LM-O and most datasets (5 mm for ITODD)
REFERENCE_WIDTH_PX = 640.0


@dataclass
class GtInstance:
    """One GT object instance of an image: pose in metres and its visible fraction."""

    obj_id: int
    R: np.ndarray  # [3, 3]
    t: np.ndarray  # [3] m
    visib_fract: float = 1.0


@dataclass
class BopScene:
    """GT of one BOP scene: per image the instances (in scene_gt order) and the camera K."""

    gt: dict[int, list[GtInstance]]
    K: dict[int, np.ndarray]
    width: int = 640
    height: int = 480


def load_targets(path: str | Path) -> list[dict]:
    """A BOP targets file (list of {scene_id, im_id, obj_id, inst_count})."""
    with open(path) as f:
        return json.load(f)


def load_bop_scene(scene_dir: str | Path, width: int = 640, height: int = 480) -> BopScene:
    """scene_gt.json, scene_gt_info.json (visib_fract; 1.0 if absent) and scene_camera.json; mm → m."""
    scene_dir = Path(scene_dir)
    sg = json.loads((scene_dir / "scene_gt.json").read_text())
    info_path = scene_dir / "scene_gt_info.json"
    si = json.loads(info_path.read_text()) if info_path.exists() else {}
    sc = json.loads((scene_dir / "scene_camera.json").read_text())
    gt: dict[int, list[GtInstance]] = {}
    for im, lst in sg.items():
        infos = si.get(im, [{}] * len(lst))
        gt[int(im)] = [
            GtInstance(
                obj_id=int(g["obj_id"]),
                R=np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3),
                t=np.asarray(g["cam_t_m2c"], np.float64).reshape(3) / MM_PER_M,
                visib_fract=float(inf.get("visib_fract", 1.0)),
            )
            for g, inf in zip(lst, infos)
        ]
    K = {int(im): np.asarray(c["cam_K"], np.float64).reshape(3, 3) for im, c in sc.items()}
    return BopScene(gt=gt, K=K, width=width, height=height)


@dataclass
class Model:
    """An object for scoring: model points (models_eval vertices) in metres, faces (for VSD), diameter (m)
    and its symmetry set (symmetry.symmetry_transformations)."""

    pts: np.ndarray
    diameter: float
    syms: tuple[np.ndarray, np.ndarray]
    faces: np.ndarray | None = None


def _organize_targets(targets: list[dict]) -> dict[int, dict[int, dict[int, dict]]]:
    org: dict[int, dict[int, dict[int, dict]]] = {}
    for tg in targets:
        org.setdefault(int(tg["scene_id"]), {}).setdefault(int(tg["im_id"]), {})[int(tg["obj_id"])] = tg
    return org


def calc_errors(
    error_type: str,
    estimates: list[BopEstimate],
    targets: list[dict],
    scenes: dict[int, BopScene],
    models: dict[int, Model],
    n_top: int = -1,
    depth_loader: Callable[[int, int], np.ndarray] | None = None,
    vsd_delta: float = VSD_DELTA_M,
    vsd_taus=VSD_TAUS,
) -> list[dict]:
    """Per kept estimate: {scene_id, im_id, obj_id, est_id, score, errors: {gt_id: [e, ...]}} (eval_calc_errors).

    error_type: "mssd" (m), "mspd" (px) or "vsd" (one value per τ; needs depth_loader(scene_id, im_id) → depth
    in metres and Model.faces).
    """
    if error_type not in ("mssd", "mspd", "vsd"):
        raise ValueError(f"error_type must be mssd, mspd or vsd, got {error_type!r}")
    ests_org: dict[tuple[int, int, int], list[BopEstimate]] = defaultdict(list)
    for e in estimates:
        ests_org[(e.scene_id, e.im_id, e.obj_id)].append(e)
    out: list[dict] = []
    for scene_id, scene_targets in _organize_targets(targets).items():
        scene = scenes[scene_id]
        for im_id, im_targets in scene_targets.items():
            im_gt = scene.gt[im_id]
            K = scene.K[im_id]
            depth = depth_loader(scene_id, im_id) if error_type == "vsd" else None
            for obj_id, target in im_targets.items():
                n_cur = None if n_top == 0 else (int(target["inst_count"]) if n_top == -1 else n_top)
                obj_ests = ests_org.get((scene_id, im_id, obj_id), [])
                ranked = sorted(enumerate(obj_ests), key=lambda x: x[1].score, reverse=True)[slice(0, n_cur)]
                m = models[obj_id]
                for est_id, est in ranked:
                    errs: dict[int, list[float]] = {}
                    for gt_id, g in enumerate(im_gt):
                        if g.obj_id != obj_id:
                            continue
                        errs[gt_id] = _error(error_type, est, g, K, m, depth, vsd_delta, vsd_taus)
                    out.append(
                        {
                            "scene_id": scene_id,
                            "im_id": im_id,
                            "obj_id": obj_id,
                            "est_id": est_id,
                            "score": est.score,
                            "errors": errs,
                        }
                    )
    return out


def _error(error_type, est, g, K, m: Model, depth, vsd_delta, vsd_taus) -> list[float]:
    if error_type == "mssd":
        if not np.linalg.norm(est.t - g.t) < m.diameter:
            return [float("inf")]
        return [pe.mssd(est.R, est.t, g.R, g.t, m.pts, m.syms)]
    if error_type == "mspd":
        return [pe.mspd(est.R, est.t, g.R, g.t, K, m.pts, m.syms)]
    if not overlapping_sphere_projections(0.5 * m.diameter, est.t, g.t):
        return [1.0] * len(vsd_taus)
    if m.faces is None:
        raise ValueError("VSD needs the model faces")
    return pe.vsd(
        est.R, est.t, g.R, g.t, depth, K, vsd_delta, list(vsd_taus), True, m.diameter, m.pts, m.faces
    )


def overlapping_sphere_projections(radius: float, p1: np.ndarray, p2: np.ndarray) -> bool:
    """bop_toolkit's approximate test that the projections of two spheres of `radius` at centres p1, p2
    overlap: ‖p1/z1 − p2/z2‖ (normalised image plane) < radius·(1/z1 + 1/z2)."""
    p1 = np.asarray(p1, np.float64).reshape(3)
    p2 = np.asarray(p2, np.float64).reshape(3)
    if p1[2] == 0 or p2[2] == 0:
        return False
    d = np.linalg.norm((p1 / p1[2])[:2] - (p2 / p2[2])[:2])
    return bool(d < radius * (1.0 / p1[2] + 1.0 / p2[2]))


def gt_valid_masks(targets: list[dict], scenes: dict[int, BopScene], visib_gt_min: float = -1) -> dict:
    """{(scene_id, im_id): [bool per GT instance]} for the target images (eval_calc_scores)."""
    valid: dict[tuple[int, int], list[bool]] = {}
    for scene_id, scene_targets in _organize_targets(targets).items():
        for im_id, im_targets in scene_targets.items():
            im_gt = scenes[scene_id].gt[im_id]
            if visib_gt_min >= 0:
                v = [g.obj_id in im_targets and g.visib_fract >= visib_gt_min for g in im_gt]
            else:
                v = [False] * len(im_gt)
                to_add = {o: int(tg["inst_count"]) for o, tg in im_targets.items()}
                for gt_id in sorted(range(len(im_gt)), key=lambda i: im_gt[i].visib_fract, reverse=True):
                    o = im_gt[gt_id].obj_id
                    if to_add.get(o, 0) > 0:
                        v[gt_id] = True
                        to_add[o] -= 1
            valid[(scene_id, im_id)] = v
    return valid


def match_poses(errs: list[dict], threshold: float, gt_valid: list[bool], max_ests: int = 0) -> list[dict]:
    """Greedy matching in order of decreasing score (pose_matching.match_poses, one error element): each
    estimate takes the unmatched valid GT with the lowest error < threshold."""
    ranked = sorted(errs, key=lambda e: e["score"], reverse=True)
    if max_ests > 0:
        ranked = ranked[:max_ests]
    matched: list[int] = []
    out = []
    for e in ranked:
        best_gt, best = -1, threshold
        for gt_id, err in e["errors"].items():
            if (not gt_valid or gt_valid[gt_id]) and gt_id not in matched and err < best:
                best_gt, best = gt_id, err
        if best_gt >= 0:
            matched.append(best_gt)
            out.append({"est_id": e["est_id"], "gt_id": best_gt, "score": e["score"], "error": best})
    return out


def localization_recall(
    errs: list[dict],
    threshold: float,
    targets: list[dict],
    scenes: dict[int, BopScene],
    gt_valid: dict,
    n_top: int = -1,
    normalize: Callable[[dict, float], float] | None = None,
) -> dict:
    """Recall at one threshold: {recall, targets_count, tp_count} (eval_calc_scores + score.py).

    errs: from calc_errors with a single value per GT (pick one τ for VSD); `normalize(err_record, e)` maps
    an error to the thresholded quantity (divide by diameter, scale by 640/width).
    """
    by_im_obj: dict[tuple[int, int, int], list[dict]] = defaultdict(list)
    for e in errs:
        rec = dict(e)
        rec["errors"] = {g: (normalize(e, v[0]) if normalize else v[0]) for g, v in e["errors"].items()}
        by_im_obj[(e["scene_id"], e["im_id"], e["obj_id"])].append(rec)
    n_targets = 0
    n_tp = 0
    for scene_id, scene_targets in _organize_targets(targets).items():
        for im_id in scene_targets:
            im_gt = scenes[scene_id].gt[im_id]
            valid = gt_valid[(scene_id, im_id)]
            matched_gt: set[int] = set()
            for obj_id in {g.obj_id for g in im_gt}:
                ms = match_poses(by_im_obj.get((scene_id, im_id, obj_id), []), threshold, valid, n_top)
                matched_gt.update(m["gt_id"] for m in ms)
                n_valid = sum(1 for gi, g in enumerate(im_gt) if g.obj_id == obj_id and valid[gi])
                n_targets += min(n_top, n_valid) if n_top > 0 else n_valid
            n_tp += sum(1 for gi in matched_gt if valid[gi])
    return {
        "recall": n_tp / float(n_targets) if n_targets else 0.0,
        "targets_count": n_targets,
        "tp_count": n_tp,
    }


def average_recall(
    estimates: list[BopEstimate],
    targets: list[dict],
    scenes: dict[int, BopScene],
    models: dict[int, Model],
    n_top: int = -1,
    visib_gt_min: float = -1,
    depth_loader: Callable[[int, int], np.ndarray] | None = None,
    vsd_delta: float = VSD_DELTA_M,
) -> dict:
    """BOP'19 AR: {"ar_mssd", "ar_mspd", "recalls_mssd", "recalls_mspd"} plus, with depth_loader,
    {"ar_vsd", "recalls_vsd" [τ][θ], "ar"} where ar = mean(ar_vsd, ar_mssd, ar_mspd)."""
    valid = gt_valid_masks(targets, scenes, visib_gt_min)
    out: dict = {"n_top": n_top, "visib_gt_min": visib_gt_min}

    def by_diameter(e, v):
        return v / models[e["obj_id"]].diameter

    def by_width(e, v):
        return v * REFERENCE_WIDTH_PX / scenes[e["scene_id"]].width

    for kind, thresholds, norm in (
        ("mssd", MSSD_THRESHOLDS, by_diameter),
        ("mspd", MSPD_THRESHOLDS, by_width),
    ):
        errs = calc_errors(kind, estimates, targets, scenes, models, n_top)
        recalls = [
            localization_recall(errs, float(th), targets, scenes, valid, n_top, norm)["recall"]
            for th in thresholds
        ]
        out[f"recalls_{kind}"] = recalls
        out[f"ar_{kind}"] = float(np.mean(recalls))
    if depth_loader is not None:
        errs = calc_errors(
            "vsd", estimates, targets, scenes, models, n_top, depth_loader, vsd_delta, VSD_TAUS
        )
        table = []
        for i_tau in range(len(VSD_TAUS)):
            errs_tau = [dict(e, errors={g: [v[i_tau]] for g, v in e["errors"].items()}) for e in errs]
            table.append(
                [
                    localization_recall(errs_tau, float(th), targets, scenes, valid, n_top)["recall"]
                    for th in VSD_THRESHOLDS
                ]
            )
        out["recalls_vsd"] = table
        out["ar_vsd"] = float(np.mean(table))
        out["ar"] = float(np.mean([out["ar_vsd"], out["ar_mssd"], out["ar_mspd"]]))
    return out
