"""Scoring a track against ground truth, and the per-frame CSV of `keyloc track` (docs/guide/track.md).

- ADD recall: the fraction of frames whose pose has ADD < 0.1·diameter (a frame without a pose counts as a miss).
- NEES: eᵀ cov6⁻¹ e of each filtered pose (keyloc/track/filter.py), mean over the frames with a pose.
- Jitter: over consecutive frames i−1, i where the object is still (GT pose unchanged), the mean model-point
  displacement between the two estimates, ADD(T̂ᵢ, T̂ᵢ₋₁) (m); a pair with a missing pose is skipped.
- Recovery: for each full occlusion (≥ `min_hidden` frames in a row with visib_fract 0), the frames from the
  reappearance (the first frame with visib_fract > 0 after it) to the first frame whose pose is updated by a
  measurement and has ADD < 0.1·diameter.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from keyloc.convert.refine import so3_log
from keyloc.score.pose_error import add, re, te
from keyloc.track import filter as F

CSV_COLUMNS = (
    "frame", "time_s", "status", "accepted", "confidence_valid", "box_source", "nis",
    "rx", "ry", "rz", "tx", "ty", "tz", "sd_rx", "sd_ry", "sd_rz", "sd_tx", "sd_ty", "sd_tz",
    "meas_rx", "meas_ry", "meas_rz", "meas_tx", "meas_ty", "meas_tz", "ms",
    "gt_rx", "gt_ry", "gt_rz", "gt_tx", "gt_ty", "gt_tz", "visib_fract", "add_m", "re_deg", "te_m", "nees",
)  # fmt: skip


def _rv(R) -> list[float]:
    return [float(v) for v in so3_log(np.asarray(R, np.float64))]


def frame_errors(R, t, cov6, gt: tuple[np.ndarray, np.ndarray] | None, pts: np.ndarray) -> dict:
    """{"add_m", "re_deg", "te_m", "nees"} of one pose against gt (None values where either is missing)."""
    if gt is None or R is None:
        return {"add_m": None, "re_deg": None, "te_m": None, "nees": None}
    Rg, tg = gt
    n = None
    if cov6 is not None:
        n = F.nees(Rg, tg, np.asarray(R), np.asarray(t), np.asarray(cov6))
    return {
        "add_m": add(np.asarray(R), np.asarray(t), Rg, tg, pts),
        "re_deg": re(np.asarray(R), Rg),
        "te_m": te(np.asarray(t), tg),
        "nees": n,
    }


def csv_row(
    rec: dict, gt: tuple[np.ndarray, np.ndarray] | None, visib: float | None, pts: np.ndarray
) -> dict:
    """One CSV row (CSV_COLUMNS) of a TrackFrame.to_json() record, with the GT columns when gt is given."""
    row: dict = {k: "" for k in CSV_COLUMNS}
    row.update(frame=rec["index"], time_s=f"{rec['time_s']:.6f}", status=rec["status"],
               accepted=int(rec["accepted"]), box_source=rec["box_source"], ms=f"{rec['ms']:.2f}")  # fmt: skip
    if rec.get("confidence_valid") is not None:
        row["confidence_valid"] = int(rec["confidence_valid"])
    if rec.get("nis") is not None:
        row["nis"] = f"{rec['nis']:.4f}"
    if rec["R"] is not None:
        for k, v in zip(("rx", "ry", "rz"), _rv(rec["R"]), strict=True):
            row[k] = f"{v:.8f}"
        for k, v in zip(("tx", "ty", "tz"), rec["t"], strict=True):
            row[k] = f"{v:.8f}"
        sd = np.sqrt(np.maximum(np.diag(np.asarray(rec["cov6"])), 0.0))
        for k, v in zip(("sd_rx", "sd_ry", "sd_rz", "sd_tx", "sd_ty", "sd_tz"), sd, strict=True):
            row[k] = f"{v:.8g}"
    m = rec.get("measured")
    if m is not None:
        for k, v in zip(("meas_rx", "meas_ry", "meas_rz"), _rv(m["R"]), strict=True):
            row[k] = f"{v:.8f}"
        for k, v in zip(("meas_tx", "meas_ty", "meas_tz"), m["t"], strict=True):
            row[k] = f"{v:.8f}"
    if gt is not None:
        for k, v in zip(("gt_rx", "gt_ry", "gt_rz"), _rv(gt[0]), strict=True):
            row[k] = f"{v:.8f}"
        for k, v in zip(("gt_tx", "gt_ty", "gt_tz"), gt[1], strict=True):
            row[k] = f"{v:.8f}"
        if visib is not None:
            row["visib_fract"] = f"{visib:.4f}"
        e = frame_errors(rec["R"], None if rec["R"] is None else rec["t"], rec["cov6"], gt, pts)
        for k in ("add_m", "re_deg", "te_m", "nees"):
            if e[k] is not None:
                row[k] = f"{e[k]:.6g}"
    return row


def write_csv(path: str | Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        w.writerows(rows)


# ---------------------------------------------------------------------------------------------- summaries


def add_errors(poses: list, gts: list, pts: np.ndarray) -> np.ndarray:
    """ADD (m) of each (R, t) or None against its GT (inf for a missing pose)."""
    return np.array(
        [np.inf if p is None else add(p[0], p[1], g[0], g[1], pts) for p, g in zip(poses, gts, strict=True)]
    )


def add_recall(poses: list, gts: list, pts: np.ndarray, diameter: float, frames=None) -> float:
    e = add_errors(poses, gts, pts)
    if frames is not None:
        e = e[np.asarray(frames)]
    return float(np.mean(e < 0.1 * diameter))


def static_pairs(gts: list, tol_m: float = 1e-9, tol_rad: float = 1e-9) -> list[int]:
    """The frames i ≥ 1 whose GT pose equals frame i−1's."""
    out = []
    for i in range(1, len(gts)):
        if (
            np.linalg.norm(gts[i][1] - gts[i - 1][1]) <= tol_m
            and np.linalg.norm(so3_log(gts[i][0] @ gts[i - 1][0].T)) <= tol_rad
        ):
            out.append(i)
    return out


def jitter(poses: list, pairs: list[int], pts: np.ndarray) -> float:
    """The mean ADD between consecutive estimates over `pairs` (module doc); nan without a usable pair."""
    d = [add(poses[i][0], poses[i][1], poses[i - 1][0], poses[i - 1][1], pts) for i in pairs
         if poses[i] is not None and poses[i - 1] is not None]  # fmt: skip
    return float(np.mean(d)) if d else float("nan")


def occlusions(visib: list[float], min_hidden: int = 10) -> list[tuple[int, int]]:
    """(first hidden frame, reappearance frame) of every run of ≥ min_hidden frames with visib_fract 0."""
    out, start = [], None
    for i, v in enumerate(list(visib) + [1.0]):
        if v <= 0.0 and start is None:
            start = i
        elif v > 0.0 and start is not None:
            if i - start >= min_hidden and i < len(visib):
                out.append((start, i))
            start = None
    return out


def recovery_frames(records: list[dict], gts: list, visib: list[float], pts: np.ndarray, diameter: float,
                    min_hidden: int = 10) -> list[int | None]:  # fmt: skip
    """Per full occlusion, the frames from reappearance to the first updated, correct pose (None: never)."""
    out: list[int | None] = []
    for _, back in occlusions(visib, min_hidden):
        got = None
        for i in range(back, len(records)):
            r = records[i]
            if r["accepted"] and r["R"] is not None:
                if add(np.asarray(r["R"]), np.asarray(r["t"]), gts[i][0], gts[i][1], pts) < 0.1 * diameter:
                    got = i - back
                    break
        out.append(got)
    return out
