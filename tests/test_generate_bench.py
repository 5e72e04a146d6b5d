"""The Generate benches run in --quick mode and print their BENCH_RESULT rows."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("script,rows", [("render.py", 3), ("raycast.py", 3)])
def test_bench_quick_mode(script, rows):
    out = subprocess.run(
        [sys.executable, str(REPO / "bench" / script), "--quick"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    results = [
        json.loads(line.split(" ", 1)[1])
        for line in out.stdout.splitlines()
        if line.startswith("BENCH_RESULT")
    ]
    assert len(results) == rows
    for r in results:
        assert math.isfinite(r["figure"]) and r["figure"] > 0 and math.isfinite(r["ratio"])
