"""What a two-stage model's settings are chosen on: a validation set of full renders (never the held-out set).

`choose_and_calibrate(predict, ...)` takes `predict(decoder, refine, t) -> records` (one record per validation
frame: the estimate and its ground truth) and
1. picks the keypoint decoder ("dark" or "local") with the higher PCK@5px over visible keypoints (t = 1);
2. keeps the refine pass (crop again at the box of the first pose) when it raises ADD < 0.1 d recall (t = 1);
3. fits the covariance scales on every in-frame keypoint (visible and occluded) at t passes, one per bin of the
   keypoints' scores (nn_server/uncertainty/calibration.py fit_binned_scales), and reports coverage at s = 1, 2
   over visible and over occluded keypoints separately.
`keyloc demo` predicts through the services; `keyloc train --pool --validation DIR` in-process.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

DECODERS = ("dark", "local")


def dataset_records(dataset_dir, estimate: Callable) -> list[dict]:
    """Records of a keyloc dataset ("test" split): `estimate(image, K, (w, h))` -> the Predictor.estimate dict."""
    from scene_server.control.bop_reader import Dataset

    ds = Dataset(dataset_dir, "test")
    out = []
    for s, i in ds.frames():
        fr = ds.frame(s, i)
        img = ds.load_rgb(fr)
        inst = fr.instances[0]
        out.append(
            {
                "est": estimate(img, fr.K, (img.shape[1], img.shape[0])),
                "uv_gt": np.asarray(inst.uv, np.float64),
                "vis": np.asarray(inst.vis),
                "R": inst.R,
                "t": inst.t,
            }
        )
    return out


def pck5_and_add(records: list[dict], vertices: np.ndarray, diameter: float) -> tuple[float, float]:
    """(PCK@5px over visible keypoints, ADD < 0.1 d recall) of records; misses count."""
    from scene_server.convert.pose_error import add

    e, ok = [], []
    for r in records:
        uv = r["est"]["uv"]
        err = np.where(np.isfinite(uv[:, 0]), np.linalg.norm(uv - r["uv_gt"], axis=1), np.inf)
        e.append(err[r["vis"] == 3])
        p = r["est"]["pose"]
        good = bool(p.get("success")) and add(
            np.asarray(p["R"]), np.asarray(p["t"]), r["R"], r["t"], vertices
        ) < (0.1 * diameter)
        ok.append(good)
    e = np.concatenate(e) if e else np.zeros(0)
    return (float((e <= 5).mean()) if e.size else 0.0), (float(np.mean(ok)) if ok else 0.0)


def calibration_from_records(records: list[dict], t: int) -> dict:
    """The checkpoint's `calibration` for the softmax covariances (module doc, step 3)."""
    from nn_server.uncertainty.calibration import (
        binned_scale,
        fit_binned_scales,
        ideal_coverage,
        mahalanobis_sq,
    )

    err, cov, vis, score = [], [], [], []
    for r in records:
        uv = r["est"]["uv"]
        inf = (r["vis"] != 0) & np.isfinite(uv[:, 0])
        err.append(uv[inf] - r["uv_gt"][inf])
        cov.append(r["est"]["cov"][inf])
        vis.append(r["vis"][inf])
        score.append(r["est"]["score"][inf])
    err, cov, vis, score = (np.concatenate(x) for x in (err, cov, vis, score))
    d2 = mahalanobis_sq(err, cov) if len(err) else np.zeros(0)
    if len(d2) < 40:
        bins = {"edges": [], "scales": [1.0], "global": 1.0}
    else:
        bins = fit_binned_scales(d2, score)
    per = binned_scale(score, bins) if len(d2) else np.ones(0)
    d2c = d2 / np.maximum(per, 1e-12)  # calibrated squared Mahalanobis distances

    def cover(mask):
        return [float((d2c[mask] <= s * s).mean()) for s in (1.0, 2.0)] if mask.any() else None

    return {
        "scales": {"softmax": bins["global"]},
        "softmax_bins": bins,
        "target_s": 1.0,
        "n_keypoints": int(len(d2)),
        "t": int(t),
        "fitted_on": "validation renders, every in-frame keypoint (visible and occluded), per score bin",
        "coverage_s": [1.0, 2.0],
        "ideal": ideal_coverage(np.array([1.0, 2.0])).tolist(),
        "coverage_visible": cover(vis == 3),
        "coverage_occluded": cover(vis != 3),
    }


def choose_and_calibrate(predict: Callable, t: int, vertices: np.ndarray, diameter: float, log) -> dict:
    """{"decoder", "refine", "validation", "validation_refine", "calibration"} (module doc)."""
    scores = {dec: pck5_and_add(predict(dec, False, 1), vertices, diameter) for dec in DECODERS}
    decoder = max(DECODERS, key=lambda d: scores[d][0])
    with_refine = pck5_and_add(predict(decoder, True, 1), vertices, diameter)
    refine = with_refine[1] > scores[decoder][1]
    log(
        "validation (t = 1): "
        + ", ".join(f"{d}: PCK@5 {s[0]:.3f} ADD {s[1]:.3f}" for d, s in scores.items())
        + f"; {decoder} + refine: ADD {with_refine[1]:.3f} -> decoder {decoder}, refine {'on' if refine else 'off'}"
    )
    cal = calibration_from_records(predict(decoder, refine, t), t)
    b = cal["softmax_bins"]
    log(
        f"calibration: softmax covariances x {', '.join(f'{x:.3g}' for x in b['scales'])} by score bin "
        f"(edges {', '.join(f'{x:.3g}' for x in b['edges'])}) on {cal['n_keypoints']} validation keypoints"
    )
    return {
        "decoder": decoder,
        "refine": bool(refine),
        "validation": {d: {"pck5": s[0], "add": s[1]} for d, s in scores.items()},
        "validation_refine": {"pck5": with_refine[0], "add": with_refine[1]},
        "calibration": cal,
    }
