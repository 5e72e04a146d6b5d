"""Every benchmark runs in its --quick mode and reports a well-formed result, so that none of them rots."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from tests.conftest import REPO

# onnx_predict's quick mode costs about 13 s here (torch.onnx.export imports torch._dynamo and onnx): its
# measuring loop runs instead in tests/test_onnx_export.py, on that file's exported model.
NOT_HERE = {"run_all.py", "onnx_predict.py"}
SCRIPTS = sorted(
    p for p in (REPO / "bench").glob("*.py") if not p.name.startswith("_") and p.name not in NOT_HERE
)


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_benchmark_quick_mode_reports_a_ratio(script):
    out = subprocess.run(
        [sys.executable, str(script), "--quick"], capture_output=True, text=True, cwd=REPO, timeout=300
    )
    assert out.returncode == 0, out.stderr[-3000:]
    rows = [json.loads(line[13:]) for line in out.stdout.splitlines() if line.startswith("BENCH_RESULT ")]
    assert rows, "no BENCH_RESULT line"
    for r in rows:
        assert {"name", "figure", "baseline", "ratio", "goal", "unit"} <= set(r)
        assert math.isfinite(r["figure"]) and r["figure"] > 0
        assert math.isfinite(r["ratio"])
