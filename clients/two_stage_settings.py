"""What a two-stage model's settings are chosen on: a validation set of full renders (never the held-out set).

`choose_and_calibrate(predict, ...)` takes `predict(decoder, refine, t) -> records` (one record per validation
frame: the estimate and its ground truth) and
1. predicts the validation set at t = 1 with each keypoint decoder ("dark", "local"), with and without the
   refine pass (crop again at the box of the first pose);
2. keeps the default, DEFAULT_SETTINGS (dark, refine on: the better one over the runs measured so far), unless
   another combination gets more poses right (ADD < 0.1 d) on enough frames to be told from chance: with b the
   frames it gets right and the default wrong, and c the reverse, it must have b - c >= max(2, 2·sqrt(b + c))
   (a paired sign test at about 2 sigma, `significantly_better`). Choosing by the raw difference picked
   settings on validation differences of 0.002 PCK and 0.02 ADD (2 of 100 frames), which did not hold on the
   held-out set;
3. fits the covariance scales on every in-frame keypoint (visible and occluded) at t passes, one per bin of the
   keypoints' scores (nn_server/uncertainty/calibration.py fit_binned_scales), and reports coverage at s = 1, 2
   over visible and over occluded keypoints separately;
4. fits the pose confidence (keyloc/convert/confidence.py) on the same records, their covariances
   rescaled to the new calibration (the poses and inliers do not depend on the covariances: RANSAC, EPnP and
   LM are unweighted), poses labelled correct when ADD < 0.1 d, and stores it as calibration["pose_confidence"].
   It needs the estimates of keyloc/convert/estimate.py (inliers, localiser score, the applied covariance
   scale), which the Predictor and the in-process estimates of `keyloc train --pool` both give.
`keyloc demo` predicts through the services; `keyloc train --pool --validation DIR` in-process.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from keyloc.decode import DECODERS as ALL_DECODERS

# The candidates validation compares: softargmax, the expectation over the whole map, is pulled towards the
# crop's centre by the background's mass, so it is kept for the thesis's networks only.
DECODERS = tuple(d for d in ALL_DECODERS if d != "softargmax")


def dataset_records(dataset_dir, estimate: Callable) -> list[dict]:
    """Records of a keyloc dataset ("test" split): `estimate(image, K, (w, h))` -> the Predictor.estimate dict."""
    from keyloc.formats.bop_reader import Dataset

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
                "K": np.asarray(fr.K, np.float64),
            }
        )
    return out


DEFAULT_SETTINGS = ("dark", True)  # (decoder, refine) kept unless validation shows another is better


def significantly_better(alt_ok: np.ndarray, base_ok: np.ndarray) -> bool:
    """Whether per-frame successes alt_ok beat base_ok on the same frames beyond chance: b - c >= max(2, 2·sqrt(b +
    c)) with b = frames alt gets right and base wrong, c the reverse (the sign test on the b + c frames where they
    differ, at about 2 standard deviations)."""
    alt_ok, base_ok = np.asarray(alt_ok, bool), np.asarray(base_ok, bool)
    b, c = int((alt_ok & ~base_ok).sum()), int((base_ok & ~alt_ok).sum())
    return b - c >= max(2.0, 2.0 * np.sqrt(b + c))


def pck5_and_poses(records: list[dict], vertices: np.ndarray, diameter: float) -> tuple[float, np.ndarray]:
    """(PCK@5px over visible keypoints, whether each record's pose has ADD < 0.1 d); misses count."""
    from keyloc.score.pose_error import add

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
    return (float((e <= 5).mean()) if e.size else 0.0), np.asarray(ok, bool)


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


def records_statistics(
    records: list[dict], calibration: dict, vertices: np.ndarray, diameter: float
) -> tuple[list[dict], list[bool]] | None:
    """(confidence.pose_statistics of each validation pose, ADD < 0.1 d of each) with the covariances rescaled
    from the scale the NN service applied (est["nn"]["covariance"]["scale"]) to `calibration`'s; frames without
    a pose are left out. None when the records are not the Predictor's (module doc, step 4)."""
    from clients.predictor import pose_statistics
    from keyloc.score.pose_error import add
    from nn_server.uncertainty.calibration import binned_scale

    stats, correct = [], []
    for r in records:
        est = r["est"]
        if "confidence" not in est or "keypoints_xyz" not in est or "K" not in r:
            return None
        pose = est["pose"]
        if not est.get("found") or not pose.get("success"):
            continue  # no pose: refused whatever the parameters
        old = ((est.get("nn") or {}).get("covariance") or {}).get("scale", 1.0)
        old = np.broadcast_to(np.asarray(old, np.float64), est["score"].shape)
        if calibration.get("softmax_bins"):
            new = np.asarray(binned_scale(est["score"], calibration["softmax_bins"]), np.float64)
        else:
            new = np.full(est["score"].shape, float((calibration.get("scales") or {}).get("softmax", 1.0)))
        cov = est["cov"] * (new / np.maximum(old, 1e-300))[:, None, None]
        loc = est["confidence"]["localizer_score"]  # the first pass's (the refine pass has none)
        stats.append(pose_statistics(est["keypoints_xyz"], est["uv"], cov, est["used"], pose, r["K"], loc))
        R, t = np.asarray(pose["R"], np.float64), np.asarray(pose["t"], np.float64)
        correct.append(bool(add(R, t, r["R"], r["t"], vertices) < 0.1 * diameter))
    return stats, correct


def confidence_from_records(
    records: list[dict], calibration: dict, vertices: np.ndarray, diameter: float, false_alarm: float = 0.05
) -> dict | None:
    """calibration["pose_confidence"] fitted on validation records (module doc, step 4), or None when the
    records are not the Predictor's. Raises ValueError when there are too few correct or wrong poses."""
    from keyloc.convert import confidence as conf

    got = records_statistics(records, calibration, vertices, diameter)
    if got is None:
        return None
    stats, correct = got
    return conf.fit_pose_confidence(
        stats,
        correct,
        false_alarm,
        fitted_on=f"validation renders ({len(records)} frames, {len(stats)} poses), ADD < 0.1 d as correct",
    )


def choose_and_calibrate(predict: Callable, t: int, vertices: np.ndarray, diameter: float, log) -> dict:
    """{"decoder", "refine", "validation" ({"dark", "dark+refine", ...: {"pck5", "add"}}), "calibration"} (module
    doc); the calibration holds "pose_confidence" when it could be fitted."""
    runs = {
        (d, r): pck5_and_poses(predict(d, r, 1), vertices, diameter) for d in DECODERS for r in (False, True)
    }
    best = max(runs, key=lambda k: (runs[k][1].mean(), runs[k][0]))  # most poses right, then PCK
    chosen = DEFAULT_SETTINGS
    if best != DEFAULT_SETTINGS and significantly_better(runs[best][1], runs[DEFAULT_SETTINGS][1]):
        chosen = best
    decoder, refine = chosen
    log(
        "validation (t = 1): "
        + ", ".join(
            f"{d}{' + refine' if r else ''}: PCK@5 {v[0]:.3f} ADD {v[1].mean():.3f}"
            for (d, r), v in runs.items()
        )
        + f" -> decoder {decoder}, refine {'on' if refine else 'off'}"
        + (
            ""
            if chosen == best
            else f" (the default; {best[0]}{' + refine' if best[1] else ''} is not better beyond chance)"
        )
    )
    final = predict(decoder, refine, t)
    cal = calibration_from_records(final, t)
    b = cal["softmax_bins"]
    log(
        f"calibration: softmax covariances x {', '.join(f'{x:.3g}' for x in b['scales'])} by score bin "
        f"(edges {', '.join(f'{x:.3g}' for x in b['edges'])}) on {cal['n_keypoints']} validation keypoints"
    )
    try:
        pc = confidence_from_records(final, cal, vertices, diameter)
    except ValueError as e:
        pc = None
        log(f"pose confidence: not fitted ({e})")
    if pc is not None:
        cal["pose_confidence"] = pc
        det = pc["validation_detection"]
        log(
            f"pose confidence: {pc['score']} score on {pc['n_correct']} correct and {pc['n_wrong']} wrong "
            f"validation poses, threshold {pc['threshold']:.3g}: {pc['validation_false_alarm']:.1%} of the correct "
            f"flagged, {'-' if det is None else f'{det:.1%}'} of the wrong"
        )
    return {
        "decoder": decoder,
        "refine": bool(refine),
        "validation": {
            f"{d}{'+refine' if r else ''}": {"pck5": v[0], "add": float(v[1].mean())}
            for (d, r), v in runs.items()
        },
        "calibration": cal,
    }
