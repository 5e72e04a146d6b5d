"""BOP'19 results CSV: `scene_id,im_id,obj_id,score,R,t,time`, read and written.

One line per pose estimate: R is 9 space-separated numbers (row-major 3x3, x_cam = R·x_model + t), t is 3
space-separated numbers in **millimetres**, time is the image's run time in seconds (−1 if unknown). The first
line may be the header. keyloc keeps t in metres: `read_bop_csv` divides by 1000 and `write_bop_csv`
multiplies by 1000, so files written here are scored by the official bop_toolkit unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
MM_PER_M = 1000.0


@dataclass
class BopEstimate:
    """One pose estimate of a BOP results file, in keyloc units (t in metres)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray  # [3, 3] float64
    t: np.ndarray  # [3] float64, metres
    time: float = -1.0


def parse_bop_line(line: str, line_no: int = 0) -> BopEstimate:
    """One CSV line → BopEstimate; ValueError naming the line on any malformed field."""
    elems = line.strip().split(",")
    if len(elems) != 7:
        raise ValueError(f"line {line_no}: expected 7 comma-separated fields, got {len(elems)}")
    try:
        R = np.array([float(x) for x in elems[4].split()], np.float64)
        t = np.array([float(x) for x in elems[5].split()], np.float64)
        est = BopEstimate(
            scene_id=int(elems[0]),
            im_id=int(elems[1]),
            obj_id=int(elems[2]),
            score=float(elems[3]),
            R=R.reshape(3, 3) if R.size == 9 else R,
            t=t / MM_PER_M,
            time=float(elems[6]),
        )
    except ValueError as e:
        raise ValueError(f"line {line_no}: {e}") from None
    if R.size != 9:
        raise ValueError(f"line {line_no}: R must have 9 numbers, got {R.size}")
    if t.size != 3:
        raise ValueError(f"line {line_no}: t must have 3 numbers, got {t.size}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise ValueError(f"line {line_no}: R and t must be finite")
    return est


def read_bop_csv(path: str | Path) -> list[BopEstimate]:
    """All estimates of a BOP'19 results CSV, in file order (t converted from mm to m)."""
    out: list[BopEstimate] = []
    with open(path) as f:
        for i, line in enumerate(f, start=1):
            if not line.strip():
                continue
            if i == 1 and HEADER in line:
                continue
            out.append(parse_bop_line(line, i))
    return out


def format_bop_line(est: BopEstimate) -> str:
    """One CSV line (no newline); numbers in Python's shortest round-trip form, t in mm."""
    R = " ".join(repr(float(x)) for x in np.asarray(est.R, np.float64).reshape(9))
    t = " ".join(repr(float(x)) for x in np.asarray(est.t, np.float64).reshape(3) * MM_PER_M)
    return f"{int(est.scene_id)},{int(est.im_id)},{int(est.obj_id)},{float(est.score)!r},{R},{t},{float(est.time)!r}"


def write_bop_csv(path: str | Path, estimates: list[BopEstimate]) -> None:
    """Write a BOP'19 results CSV with the header line."""
    lines = [HEADER] + [format_bop_line(e) for e in estimates]
    Path(path).write_text("\n".join(lines) + "\n")
