"""The demo's figures and report: the keypoint-set picture, the headline numbers from the evaluation, report.md
and the printed summary (clients/cmd_demo.py runs the demo)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

ARTEFACTS = (
    "report.md",
    "metrics.json",
    "keypoints.png",
    "contact_sheet.png",
    "pck_at_c.png",
    "precision_at_s.png",
    "add_accuracy.png",
    "model.pt",
    "keypoints_fps.json",
    "keypoints_surf.json",
)


def keypoints_figure(scene, mesh_id: str, camera, sets: dict, path: Path) -> Path:
    """The object rendered by the scene service with each keypoint set drawn over it (two views)."""
    import cv2

    from keyloc.control.randomize import axis_angle_to_matrix

    K = camera.K
    tiles = []
    for axis, angle in (((1.0, 0.4, 0.2), 2.3), ((-0.3, 1.0, 0.5), 2.6)):
        a = np.asarray(axis) / np.linalg.norm(axis)
        R = axis_angle_to_matrix(a, angle)
        t = np.array([0.0, 0.0, 0.32])
        pose = {"mesh_id": mesh_id, "R": R.tolist(), "t": t.tolist(), "K": K.tolist()}
        _, bufs = scene.render(
            **pose,
            width=camera.width,
            height=camera.height,
            options={"ambient": [0.5, 0.5, 0.5], "bg_color": [235, 235, 235], "antialias": True},
            timeout_s=60,
        )
        img = np.ascontiguousarray(bufs["rgb"]).copy()
        for (_name, xyz), colour, marker in zip(
            sets.items(), ((220, 30, 30), (20, 90, 230)), (cv2.MARKER_SQUARE, cv2.MARKER_TILTED_CROSS)
        ):
            res, pbufs = scene.project(
                **pose,
                width=camera.width,
                height=camera.height,
                points=np.ascontiguousarray(xyz, np.float64),
                timeout_s=60,
            )
            uv, vis = pbufs["uv"], pbufs["vis"]
            for (u, v), code in zip(uv, vis):
                if not np.all(np.isfinite([u, v])):
                    continue
                thick = 2 if code == 3 else 1  # visible: bold; hidden: thin
                cv2.drawMarker(img, (int(round(u)), int(round(v))), colour, marker, 12, thick, cv2.LINE_AA)
        tiles.append(img)
    sheet = np.hstack(tiles)
    y = 22
    for (name, _), colour in zip(sets.items(), ((220, 30, 30), (20, 90, 230))):
        cv2.putText(sheet, name, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 2, cv2.LINE_AA)
        y += 24
    cv2.imwrite(str(path), sheet[:, :, ::-1])
    return path


def pool_mean_uv(pool_dir: Path) -> np.ndarray:
    """[K, 2] mean location of each keypoint over the pool's views where it is in the image: the constant
    predictor's guess (what a network that ignores the image would learn from these views)."""
    from keyloc.formats.pool import Pool

    pool = Pool(pool_dir)
    s, c = None, None
    for i in range(len(pool)):
        r = pool.record(i)
        uv, vis = np.asarray(r["uv"], np.float64), np.asarray(r["vis"])
        if s is None:
            s, c = np.zeros_like(uv), np.zeros(len(uv))
        ok = vis != 0
        s[ok] += uv[ok]
        c[ok] += 1
    pool.close()
    return s / np.maximum(c, 1)[:, None]


def _frac(x: np.ndarray, mask: np.ndarray, c: float) -> float | None:
    return float((x[mask] <= c).mean()) if mask.any() else None


def _coverage(d2: np.ndarray, mask: np.ndarray, s: float) -> float | None:
    m = mask & np.isfinite(d2)
    return float((d2[m] <= s * s).mean()) if m.any() else None


REPORT_S = (1.0, 2.0, 3.0)  # coverage is reported at these Mahalanobis radii
MIN_CLASS = 20  # keypoints a visibility class needs for its coverage to count in class_coverage_error


def constant_d2(err: np.ndarray, inframe: np.ndarray) -> np.ndarray:
    """d**2 of a constant isotropic covariance sigma**2 * I calibrated as keyloc calibrates its own (coverage at
    s = 1 matched over every in-frame keypoint, nn_server/uncertainty/calibration.py fit_scale), but on the
    held-out keypoints themselves, so the best such constant: d**2 = |e|**2 / sigma**2 with sigma**2 the
    (1 - exp(-1/2))-quantile of |e|**2. The baseline a covariance that tracks the error must beat."""
    e2 = np.where(np.isfinite(err), err * err, np.inf)
    m = inframe & np.isfinite(e2)
    if not m.any():
        return np.full(err.shape, np.nan)
    k = float(np.quantile(e2[m], 1.0 - np.exp(-0.5), method="inverted_cdf"))
    return e2 / max(k, 1e-12)


def class_coverage_error(d2: np.ndarray, vis: np.ndarray, radii=(1.0, 2.0)) -> float | None:
    """The mean over the visibility classes (visible, occluded, self-occluded) with at least MIN_CLASS keypoints
    and over the radii s of |coverage at s - (1 - exp(-s**2 / 2))|: small only when the covariances follow the
    error from one class to the next and into the tails (a constant covariance is too wide for visible and
    far too narrow for occluded keypoints)."""
    devs = []
    for code in (3, 1, 2):
        if ((vis == code) & np.isfinite(d2)).sum() >= MIN_CLASS:
            devs += [abs(_coverage(d2, vis == code, s) - (1.0 - float(np.exp(-0.5 * s * s)))) for s in radii]
    return float(np.mean(devs)) if devs else None


def confidence_numbers(per: list[dict], add_ok: np.ndarray) -> dict:
    """Pose confidence on the held-out poses: the share of wrong poses (ADD >= 0.1 d) flagged (not valid) and
    of correct ones kept (valid); frames without a pose are left out (they are refused whatever the score)."""
    valid = np.array([bool((m.get("confidence") or {}).get("valid")) for m in per])
    posed = np.array([bool(m["success"]) for m in per])
    wrong, right = posed & ~add_ok, posed & add_ok
    return {
        "confidence_wrong_flagged": float((~valid[wrong]).mean()) if wrong.any() else None,
        "confidence_correct_kept": float(valid[right].mean()) if right.any() else None,
        "n_wrong_poses": int(wrong.sum()),
        "n_correct_poses": int(right.sum()),
    }


def demo_numbers(eval_metrics: dict, heldout_dir: Path, pool_dir: Path, width: int, height: int) -> dict:
    """The demo's headline figures from the evaluation's per-target errors and the held-out ground truth.

    Keypoint figures in original image pixels; "visible" = vis 3, "occluded" = vis 1 (another object hides it),
    "in-frame" = vis != 0. Baselines that use no image: the constant predictor (each keypoint at its mean pool
    location) and the shuffled-frame predictor (each frame gets the ground truth of the next frame).
    """
    from keyloc.formats.bop_reader import Dataset

    run = next(iter(eval_metrics["runs"].values()))
    agg, per = run["aggregate"], run["per_target"]
    ds = Dataset(heldout_dir, "test")
    const_uv = pool_mean_uv(pool_dir)
    rows = []
    for m in per:
        fr = ds.frame(int(m["scene_id"]), int(m["im_id"]))
        inst = next(i for i in fr.instances if i.gt_id == m["gt_id"])
        extras = (fr.randomization or {}).get("extras") or []
        rows.append(
            {
                "err": np.array([np.inf if e is None else e for e in m["kp_err_px"]], np.float64),
                "d2": np.array([np.nan if d is None else d for d in m.get("kp_d2") or []], np.float64),
                "vis": np.asarray(inst.vis),
                "uv": np.asarray(inst.uv, np.float64),
                "n_occluders": sum(1 for e in extras if e.get("role") == "occluder"),
                "add_ok": bool(
                    m["success"] and m["add_m"] is not None and m["add_m"] < 0.1 * run_diameter(eval_metrics)
                ),
            }
        )
    e = np.concatenate([r["err"] for r in rows])
    d2 = np.concatenate([r["d2"] if len(r["d2"]) else np.full(len(r["err"]), np.nan) for r in rows])
    vis = np.concatenate([r["vis"] for r in rows])
    e_const = np.concatenate([np.linalg.norm(const_uv - r["uv"], axis=1) for r in rows])
    e_shuf = np.concatenate(
        [np.linalg.norm(rows[(i + 1) % len(rows)]["uv"] - r["uv"], axis=1) for i, r in enumerate(rows)]
    )
    visible, occluded, inframe = vis == 3, vis == 1, vis != 0
    occ_frames = np.array([r["n_occluders"] > 0 for r in rows])
    add_ok = np.array([r["add_ok"] for r in rows])
    err = agg["errors"]
    loc = agg.get("localizer") or {}
    return {
        "n_frames": len(rows),
        "n_visible": int(visible.sum()),
        "n_occluded": int(occluded.sum()),
        "n_inframe": int(inframe.sum()),
        "pck5_visible": _frac(e, visible, 5.0),
        "pck2_visible": _frac(e, visible, 2.0),
        "pck5_inframe": _frac(e, inframe, 5.0),
        "pck5_occluded": _frac(e, occluded, 5.0),
        "pck10_inframe": _frac(e, inframe, 10.0),
        "pck10_constant_inframe": _frac(e_const, inframe, 10.0),
        "pck10_shuffled_inframe": _frac(e_shuf, inframe, 10.0),
        "kp_err_median_visible_px": float(np.median(e[visible])) if visible.any() else None,
        "add_0.1d": agg["recall"]["add_0.1d"],
        "add_0.1d_no_occluder": float(add_ok[~occ_frames].mean()) if (~occ_frames).any() else None,
        "add_0.1d_occluded_frames": float(add_ok[occ_frames].mean()) if occ_frames.any() else None,
        "n_frames_with_occluders": int(occ_frames.sum()),
        "5deg_5cm": agg["recall"]["5deg_5cm"],
        "success_rate": agg["success_rate"],
        "re_median_deg": err["re_deg"]["median"],
        "te_median_mm": None if err["te_m"]["median"] is None else 1e3 * err["te_m"]["median"],
        "coverage_s": list(REPORT_S),
        "coverage_visible": [_coverage(d2, visible, s) for s in REPORT_S],
        "coverage_occluded": [_coverage(d2, occluded, s) for s in REPORT_S],
        "coverage_self_occluded": [_coverage(d2, vis == 2, s) for s in REPORT_S],
        "coverage_inframe": [_coverage(d2, inframe, s) for s in REPORT_S],
        "coverage_ideal": [1 - float(np.exp(-0.5 * s * s)) for s in REPORT_S],
        "coverage_class_error": class_coverage_error(d2, vis),
        "coverage_class_error_constant": class_coverage_error(constant_d2(e, inframe), vis),
        **confidence_numbers(per, add_ok),
        "localizer_found_rate": loc.get("found_rate"),
        "localizer_centre_inside_rate": loc.get("centre_inside_rate"),
        "localizer_box_iou_median": (loc.get("box_iou") or {}).get("median"),
        "bop_ar_mssd": agg["bop19"].get("ar_mssd"),
        "bop_ar_mspd": agg["bop19"].get("ar_mspd"),
    }


def run_diameter(eval_metrics: dict) -> float:
    return float(eval_metrics["diameters_m"][0])


def _f(v, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _pair(v: list | None, digits: int = 3) -> str:
    return "–" if not v else " / ".join(_f(x, digits) for x in v)


def report_markdown(m: dict) -> str:
    r, tm, mc = m["results"], m["timing_s"], m["machine"]
    stages = (m["training"] or {}).get("stages") or {}
    ch = m["chosen_on_validation"]
    goals = m["goals"]
    lines = [
        "# keyloc demo",
        "",
        f"A two-stage keypoint pose estimator (localiser + crop keypoint network) trained from nothing but a CAD "
        f"model ({m['mesh']}) and a camera: {m['budget']['pool']} object views rendered once, composited onto new "
        f"backgrounds for {m['budget']['minutes']:g} minutes of training, evaluated on {r['n_frames']} held-out "
        f"full renders (another seed, occluders in {m['heldout']['occluder_probability']:.0%} of the frames), with "
        f"no ground truth at test time. Scenario: {m['scenario']['rotation']} orientations, object "
        f"{m['scenario']['distance_m'][0]:g}-{m['scenario']['distance_m'][1]:g} m from the camera.",
        "",
        f"Machine: {mc['cpu']}, {mc['cpu_count']} CPU(s), KEYLOC_THREADS={mc['threads']}, load average at start "
        f"{', '.join(f'{x:.2f}' for x in mc['load_avg_at_start'] or [])}. Total wall time {tm['total']:.0f} s "
        f"({tm['total'] / 60:.1f} min).",
        "",
        "## Results (held-out renders)",
        "",
        "| figure | value | goal |",
        "|---|---|---|",
        f"| PCK@5px, visible keypoints | {_f(r['pck5_visible'])} | ≥ {goals['pck5_visible']} |",
        f"| PCK@2px, visible keypoints | {_f(r['pck2_visible'])} | – |",
        f"| PCK@5px, occluded keypoints / all in-frame | {_f(r['pck5_occluded'])} / {_f(r['pck5_inframe'])} | – |",
        f"| PCK@10px in-frame: model / constant / shuffled frames | {_f(r['pck10_inframe'])} / "
        f"{_f(r['pck10_constant_inframe'])} / {_f(r['pck10_shuffled_inframe'])} | – |",
        f"| ADD < 0.1 d recall | {_f(r['add_0.1d'])} | ≥ {goals['add_0.1d']} |",
        f"| ADD < 0.1 d: frames without / with occluders | {_f(r['add_0.1d_no_occluder'])} / "
        f"{_f(r['add_0.1d_occluded_frames'])} ({r['n_frames_with_occluders']} with) | – |",
        f"| 5° 5 cm recall | {_f(r['5deg_5cm'])} | – |",
        f"| median rotation / translation error | {_f(r['re_median_deg'], 2)}° / {_f(r['te_median_mm'], 1)} mm | – |",
        f"| median keypoint error, visible | {_f(r['kp_err_median_visible_px'], 2)} px | – |",
        f"| coverage at s = 1 / 2 / 3, visible | {_pair(r['coverage_visible'])} | ideal {_pair(r['coverage_ideal'])} |",
        f"| coverage at s = 1 / 2 / 3, occluded | {_pair(r['coverage_occluded'])} | ideal {_pair(r['coverage_ideal'])} |",
        f"| coverage at s = 1 / 2 / 3, self-occluded | {_pair(r.get('coverage_self_occluded'))} | ideal "
        f"{_pair(r['coverage_ideal'])} |",
        f"| coverage error, mean over classes and s = 1, 2: model / best constant covariance | "
        f"{_f(r.get('coverage_class_error'))} / {_f(r.get('coverage_class_error_constant'))} | – |",
        f"| pose confidence: wrong poses flagged / correct kept | {_f(r.get('confidence_wrong_flagged'))} of "
        f"{r.get('n_wrong_poses', 0)} / {_f(r.get('confidence_correct_kept'))} of {r.get('n_correct_poses', 0)} "
        "| ≥ 0.9 / ≥ 0.9 |",
        f"| localiser: found / centre inside the GT box / median box IoU | {_f(r['localizer_found_rate'])} / "
        f"{_f(r['localizer_centre_inside_rate'])} / {_f(r['localizer_box_iou_median'])} | – |",
        f"| BOP AR_MSSD / AR_MSPD | {_f(r['bop_ar_mssd'])} / {_f(r['bop_ar_mspd'])} | – |",
        f"| total wall time | {tm['total'] / 60:.1f} min | ≤ {goals['minutes_total']:g} min |",
        "",
        "Pixels are original image pixels. PCK@c: fraction of keypoints within c px of ground truth (misses count). "
        f"Chosen on the validation set (never the held-out one): decoder {ch['decoder']}, refine pass "
        f"{'on' if ch['refine'] else 'off'}; covariance scale {_f(ch['calibration']['scales']['softmax'])} fitted "
        f"on {ch['calibration']['n_keypoints']} validation keypoints (visible and occluded).",
        "",
        "## Steps",
        "",
        "| step | seconds |",
        "|---|---|",
        *[f"| {k} | {v:.1f} |" for k, v in tm.items() if k != "total"],
        "",
        "Training: "
        + "; ".join(
            f"{k}: {v['step']} steps, {v['steps_per_s'] or 0:.2f} steps/s, data wait {v['data_wait_fraction']:.1%}"
            for k, v in stages.items()
        )
        + f". Pool: {m['pool']['n_views']} views at {m['pool']['views_per_s']:.0f} views/s.",
        "",
        "## Pictures",
        "",
        "![keypoints](keypoints.png)",
        "",
        "Held-out overlays (cyan: ground-truth outline, green: estimate, red: keypoints, yellow: 2-sigma ellipses):",
        "",
        "![contact sheet](contact_sheet.png)",
        "",
        "![PCK@c](pck_at_c.png) ![precision@s](precision_at_s.png) ![ADD](add_accuracy.png)",
        "",
        "Every metric of the scoring library, per target: evaluation/metrics.json and evaluation/report.md.",
        "",
    ]
    return "\n".join(lines)


def summary_table(m: dict) -> str:
    r, g = m["results"], m["goals"]
    rows = [
        ("PCK@5px visible", _f(r["pck5_visible"]), f">= {g['pck5_visible']}"),
        ("PCK@2px visible", _f(r["pck2_visible"]), ""),
        ("ADD<0.1d recall", _f(r["add_0.1d"]), f">= {g['add_0.1d']}"),
        (
            "coverage s=1 vis/occl",
            f"{_f(r['coverage_visible'][0])}/{_f(r['coverage_occluded'][0])}",
            "ideal 0.393",
        ),
        ("wall time", f"{m['timing_s']['total'] / 60:.1f} min", f"<= {g['minutes_total']:g} min"),
    ]
    w = max(len(a) for a, _, _ in rows)
    return "\n".join(f"  {a.ljust(w)}  {b:>12}  {c}" for a, b, c in rows)


def write_outputs(out: Path, metrics: dict, report: str) -> None:
    from keyloc.score.evaluate import clean_json

    (out / "metrics.json").write_text(json.dumps(clean_json(metrics), indent=1, allow_nan=False))
    (out / "report.md").write_text(report)
    for name in ARTEFACTS:
        if (out / name).exists():
            print(f"wrote {out / name}")
