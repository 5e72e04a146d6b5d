"""`keyloc train` on a dataset folder (keyloc/BOP layout), and resuming after kill -9 (clients/cmd_train.py)."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from nn_synth import synth_frames, write_dataset

from nn_server import checkpoint as C

REPO = Path(__file__).resolve().parents[1]
STEPS = 30


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds"), synth_frames(24, seed=1))


def _cmd(dataset, out):
    return [
        sys.executable,
        "-m",
        "clients.cmd_train",
        "--dataset",
        str(dataset),
        "--out",
        str(out),
        "--steps",
        str(STEPS),
        "--input",
        "64x64",
        "--model-config",
        '{"features": 16}',
        "--batch",
        "4",
        "--ckpt-every",
        "5",
        "--val-every",
        "0",
        "--deterministic",
        "--threads",
        "1",
        "--sigma-px",
        "6",
    ]


def _losses(csv_path):
    with open(csv_path) as f:
        return {int(r["step"]): float(r["loss"]) for r in csv.DictReader(f)}


def test_kill_9_then_resume_continues_with_the_uninterrupted_losses(dataset, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "KEYLOC_THREADS": "1"}
    ref_out = tmp_path / "ref" / "m.ckpt"
    out = tmp_path / "run" / "m.ckpt"
    # the uninterrupted reference and the run to be killed go side by side (independent, 1 thread each)
    ref_p = subprocess.Popen(
        _cmd(dataset, ref_out), cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    p = subprocess.Popen(
        _cmd(dataset, out), cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 240
    while not out.exists():
        assert p.poll() is None, "training ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert ref_p.wait(timeout=300) == 0, ref_p.stderr.read()
    ref = _losses(ref_out.with_suffix(".csv"))
    assert sorted(ref) == list(range(1, STEPS + 1))
    assert (ref_out.with_suffix(".png")).stat().st_size > 0
    # the finished run calibrated its covariances on the held-out frames (one positive scale per method)
    scales = C.load_checkpoint(ref_out)["calibration"]["scales"]
    assert set(scales) >= {"moments", "explicit"} and all(v > 0 for v in scales.values())
    ck = C.load_checkpoint(out)  # never a half-written file
    c = ck["step"]
    assert 5 <= c <= STEPS - 10
    subprocess.run(
        _cmd(dataset, out) + ["--resume"], cwd=REPO, env=env, check=True, capture_output=True, timeout=300
    )
    got = _losses(out.with_suffix(".csv"))
    for s in range(c + 1, c + 11):
        assert abs(got[s] - ref[s]) <= 1e-6, (s, got[s], ref[s])
    assert C.load_checkpoint(out)["step"] == STEPS
