"""BOP'19 results CSV: `scene_id,im_id,obj_id,score,R,t,time`, read and written.

One line per pose estimate: R is 9 space-separated numbers (row-major 3x3, x_cam = R·x_model + t), t is 3
space-separated numbers in **millimetres**, time is the image's run time in seconds (−1 if unknown). The first
line may be the header. keyloc keeps t in metres: `read_bop_csv` divides by 1000 and `write_bop_csv`
multiplies by 1000, so files written here are scored by the official bop_toolkit unchanged.

The reader accepts what bop_toolkit's `inout.load_bop_results` accepts (fields by position, the header only
on line 1) and blank lines besides. A malformed file raises `BopCsvError`, one line that names the file, the
line and the field ("results.csv line 5: R has 8 numbers, expected 9 (row-major 3x3)"). The writer emits
only what that loader reads: the exact header, 7 fields, no blank line, finite numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from keyloc.pixels import MM_PER_M

COLUMNS = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")
HEADER = ",".join(COLUMNS)
# bop_toolkit's eval_bop19_pose.py: estimates of one image must report the same time within 1 ms.
TIME_TOLERANCE_S = 0.001


class BopCsvError(ValueError):
    """A malformed BOP results file; the message names the file, the line and the field."""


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
    line: int = 0  # line of the file it was read from (1-based; 0 when not read from a file)


def _int_field(name: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{name} {text.strip()!r} is not an integer") from None


def _float_field(name: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{name} {text.strip()!r} is not a number") from None
    if not np.isfinite(v):
        raise ValueError(f"{name} is {text.strip()}, not a finite number")
    return v


def _vector_field(name: str, text: str, n: int, what: str) -> np.ndarray:
    parts = text.split()
    if len(parts) != n:
        raise ValueError(f"{name} must have {n} numbers ({what}), got {len(parts)}")
    out = np.empty(n, np.float64)
    for i, p in enumerate(parts):
        try:
            out[i] = float(p)
        except ValueError:
            raise ValueError(f"{name} number {i + 1} of {n}, {p!r}, is not a number") from None
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be finite, got {text.strip()!r}")
    return out


def parse_bop_line(line: str, line_no: int = 0) -> BopEstimate:
    """One CSV line → BopEstimate; ValueError "line N: FIELD ..." naming the line and the field."""
    elems = line.strip().split(",")
    if len(elems) != len(COLUMNS):
        raise ValueError(
            f"line {line_no}: expected {len(COLUMNS)} comma-separated fields ({HEADER}), got {len(elems)}"
        )
    f = dict(zip(COLUMNS, elems))
    try:
        return BopEstimate(
            scene_id=_int_field("scene_id", f["scene_id"]),
            im_id=_int_field("im_id", f["im_id"]),
            obj_id=_int_field("obj_id", f["obj_id"]),
            score=_float_field("score", f["score"]),
            R=_vector_field("R", f["R"], 9, "row-major 3x3").reshape(3, 3),
            t=_vector_field("t", f["t"], 3, "x y z in mm") / MM_PER_M,
            time=_float_field("time", f["time"]),
            line=line_no,
        )
    except ValueError as e:
        raise ValueError(f"line {line_no}: {e}") from None


def _check_header(fields: list[str], line_no: int) -> None:
    names = [x.strip() for x in fields]
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise ValueError(
            f"line {line_no}: the header lacks column(s) {', '.join(missing)} (BOP'19 results need {HEADER})"
        )
    raise ValueError(
        f"line {line_no}: the header must read {HEADER} (fields by position), got {','.join(names)}"
    )


def read_bop_csv(path: str | Path) -> list[BopEstimate]:
    """All estimates of a BOP'19 results CSV, in file order (t converted from mm to m).

    Raises BopCsvError naming the file, line and field for a malformed header or line."""
    out: list[BopEstimate] = []
    with open(path) as f:
        for i, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                if i == 1 and HEADER in line:
                    continue
                if i == 1:
                    first = line.split(",")[0].strip()
                    if first and not first.lstrip("+-").isdigit():  # a header, but not BOP's
                        _check_header(line.strip().split(","), i)
                out.append(parse_bop_line(line, i))
            except ValueError as e:
                raise BopCsvError(f"{path} {e}") from None
    return out


def average_time_per_image(estimates: list[BopEstimate], path: str | Path = "results") -> float:
    """BOP'19's time: the mean over images of the per-image time, −1 when any estimate lacks one (time < 0).

    All estimates of one image must give the same time (within 1 ms, as bop_toolkit requires); BopCsvError
    naming the first line that disagrees otherwise."""
    times: dict[tuple[int, int], BopEstimate] = {}
    for e in estimates:
        if e.time < 0:
            return -1.0
        first = times.setdefault((e.scene_id, e.im_id), e)
        if abs(first.time - e.time) > TIME_TOLERANCE_S:
            raise BopCsvError(
                f"{path} line {e.line}: time {e.time!r} differs from {first.time!r} (line {first.line}) for the "
                f"same image (scene {e.scene_id}, image {e.im_id}); BOP's time is per image"
            )
    return float(np.mean([e.time for e in times.values()])) if times else -1.0


def format_bop_line(est: BopEstimate) -> str:
    """One CSV line (no newline); numbers in Python's shortest round-trip form, t in mm."""
    R = np.asarray(est.R, np.float64).reshape(9)
    t = np.asarray(est.t, np.float64).reshape(3) * MM_PER_M
    score, time = float(est.score), float(est.time)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.isfinite(score) and np.isfinite(time)):
        raise ValueError(
            f"estimate scene {est.scene_id} image {est.im_id} object {est.obj_id}: R, t, score and time must be "
            "finite (bop_toolkit cannot read nan or inf)"
        )
    R_txt = " ".join(repr(float(x)) for x in R)
    t_txt = " ".join(repr(float(x)) for x in t)
    return f"{int(est.scene_id)},{int(est.im_id)},{int(est.obj_id)},{score!r},{R_txt},{t_txt},{time!r}"


def write_bop_csv(path: str | Path, estimates: list[BopEstimate]) -> None:
    """Write a BOP'19 results CSV with the header line (no blank line: bop_toolkit rejects one)."""
    lines = [HEADER] + [format_bop_line(e) for e in estimates]
    Path(path).write_text("\n".join(lines) + "\n")
