"""Shared bits of the benchmarks: each script ends by printing one `BENCH_RESULT {json}` line that
bench/run_all.py collects into bench/RESULTS.md."""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"


def median_ratio(pairs: list[tuple[float, float]]) -> float:
    """Median over (keyloc, baseline) pairs of keyloc / baseline (both 'higher is better' rates)."""
    return statistics.median(a / b for a, b in pairs)


def emit(
    name: str,
    figure: float,
    baseline: float,
    unit: str,
    goal: str,
    ratio: float | None = None,
    notes: str = "",
    baseline_name: str = "",
) -> dict:
    row = {
        "name": name,
        "figure": figure,
        "baseline": baseline,
        "baseline_name": baseline_name,
        "unit": unit,
        "ratio": ratio if ratio is not None else (figure / baseline if baseline else float("nan")),
        "goal": goal,
        "notes": notes,
        "machine": machine(),
    }
    print("BENCH_RESULT " + json.dumps(row), flush=True)
    return row
