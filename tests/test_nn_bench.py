"""bench/train.py --quick runs and reports its ratio against the bare loop measured in the same run."""

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_train_bench_quick_reports_trainer_vs_bare_loop():
    out = subprocess.run(
        [sys.executable, "bench/train.py", "--quick", "--threads", "1"],
        cwd=REPO,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    steps = rows[0]["steps"]
    acc = rows[1]["bf16"]
    assert steps["trainer_step_s"] > 0 and steps["bare_step_s"] > 0 and steps["gflop_per_step"] > 0
    # a generous floor: the claim (>= 0.95) is measured by the full bench; this catches a broken trainer path
    assert steps["ratio_steps_per_s"] > 0.7
    assert acc["keypoints"] == 100 and 0 <= acc["within_0.5px"] <= 1
