"""bench/mc_dropout.py --quick runs, and its shared-trunk path agrees with the naive one."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_mc_dropout_bench_quick():
    out = subprocess.run(
        [sys.executable, str(REPO / "bench" / "mc_dropout.py"), "--quick"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert out.returncode == 0, out.stderr
    rows = [
        json.loads(line.split(" ", 1)[1])
        for line in out.stdout.splitlines()
        if line.startswith("BENCH_RESULT ")
    ]
    assert len(rows) == 2
    for r in rows:
        assert r["figure"] > 0 and r["baseline"] > 0 and r["ratio"] == r["figure"] / r["baseline"]
    diff = next(line for line in out.stdout.splitlines() if line.startswith("shared vs naive max abs diff"))
    assert float(diff.rsplit(" ", 1)[1]) <= 1e-5
