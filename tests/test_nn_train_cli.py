"""`keyloc train` on a dataset folder (keyloc/BOP layout), and resuming after kill -9 (clients/cmd_train.py)."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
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


# ------------------------------------------------------------------------------- refusals: one line, exit != 0


def _train(capsys, *argv: str) -> tuple[int, list[str]]:
    """`keyloc train ...` in this process: (exit code, the lines it wrote to stderr)."""
    from clients.cmd_train import main

    code = main(list(argv))
    return code, capsys.readouterr().err.strip().splitlines()


def _quick(dataset, out, *extra: str) -> list[str]:
    return [
        "--dataset", str(dataset), "--out", str(out), "--steps", "2", "--input", "64x64",
        "--model-config", '{"features": 8}', "--batch", "2", "--val-fraction", "0", "--threads", "1",
        "--calibrate-mc", "0", *extra,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def hashed_dataset(tmp_path_factory):
    """The synthetic dataset with a keypoint-set file whose sha256 is its real canonical hash."""
    import json

    from keyloc.keypoints import canonical_sha256

    root = write_dataset(tmp_path_factory.mktemp("hashed"), synth_frames(6, seed=2))
    path = root / "keypoints" / "obj_000001.json"
    d = json.loads(path.read_text())
    d["sha256"] = canonical_sha256([k["name"] for k in d["keypoints"]], [k["xyz"] for k in d["keypoints"]])
    path.write_text(json.dumps(d))
    return root


def _keypoint_file(tmp_path, dataset, name: str, edit) -> Path:
    import json

    d = json.loads((dataset / "keypoints" / "obj_000001.json").read_text())
    edit(d)
    p = tmp_path / name
    p.write_text(json.dumps(d))
    return p


def test_train_refuses_an_existing_checkpoint_without_resume_or_overwrite(dataset, tmp_path, capsys):
    out = tmp_path / "m.ckpt"
    out.write_bytes(b"an earlier run's checkpoint")
    code, err = _train(capsys, *_quick(dataset, out))
    assert code != 0 and len(err) == 1
    assert str(out) in err[0] and "--resume" in err[0] and "--overwrite" in err[0]
    assert out.read_bytes() == b"an earlier run's checkpoint"


def test_train_overwrite_replaces_an_existing_checkpoint(dataset, tmp_path, capsys):
    out = tmp_path / "m.ckpt"
    out.write_bytes(b"an earlier run's checkpoint")
    code, _ = _train(capsys, *_quick(dataset, out, "--overwrite"))
    assert code == 0 and C.load_checkpoint(out)["step"] == 2


def test_train_help_documents_overwrite_beside_resume():
    from clients.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0].choices["train"]
    text = " ".join(sub.format_help().split())
    assert "--overwrite" in text and "--resume" in text
    assert "refuses to replace an existing --out" in text


def test_train_on_a_missing_dataset_folder_is_one_line(tmp_path, capsys):
    missing = tmp_path / "no-such-dataset"
    code, err = _train(capsys, *_quick(missing, tmp_path / "m.ckpt"))
    assert code != 0 and len(err) == 1 and str(missing) in err[0]
    assert not (tmp_path / "m.ckpt").exists()


def test_resume_from_random_bytes_is_one_line_and_never_suggests_weights_only_false(
    dataset, tmp_path, capsys
):
    out = tmp_path / "m.ckpt"
    out.write_bytes(np.random.default_rng(0).bytes(4096))
    code, err = _train(capsys, *_quick(dataset, out, "--resume"))
    assert code != 0 and len(err) == 1, err
    assert str(out) in err[0] and "corrupt" in err[0]
    assert "weights_only" not in err[0] and "trust" not in err[0]


def test_a_checkpoint_holding_python_objects_is_refused_without_weights_only_advice(tmp_path):
    import torch

    path = tmp_path / "objects.ckpt"
    torch.save({"format": C.FORMAT, "payload": Path("a path object")}, path)
    with pytest.raises(C.CheckpointError) as e:
        C.load_checkpoint(path)
    msg = str(e.value)
    assert "\n" not in msg and "weights_only" not in msg and "safe_globals" not in msg
    assert "other than tensors and plain types" in msg


def test_train_keypoints_of_another_set_is_refused(hashed_dataset, tmp_path, capsys):
    from keyloc.keypoints import canonical_sha256

    def shift(d):
        for k in d["keypoints"]:
            k["xyz"][1] += 0.005
        d["sha256"] = canonical_sha256(
            [k["name"] for k in d["keypoints"]], [k["xyz"] for k in d["keypoints"]]
        )

    other = _keypoint_file(tmp_path, hashed_dataset, "other.json", shift)
    code, err = _train(capsys, *_quick(hashed_dataset, tmp_path / "m.ckpt", "--keypoints", str(other)))
    assert code != 0 and len(err) == 1, err
    assert str(other) in err[0] and "obj_000001.json" in err[0]
    assert not (tmp_path / "m.ckpt").exists()


def test_train_keypoints_with_a_wrong_sha256_is_refused(hashed_dataset, tmp_path, capsys):
    def lie(d):
        d["sha256"] = "0" * 64

    wrong = _keypoint_file(tmp_path, hashed_dataset, "wrong.json", lie)
    code, err = _train(capsys, *_quick(hashed_dataset, tmp_path / "m.ckpt", "--keypoints", str(wrong)))
    assert code != 0 and len(err) == 1 and str(wrong) in err[0] and "sha256" in err[0]


def test_the_datasets_own_keypoint_file_is_accepted_and_its_hash_goes_into_the_checkpoint(
    hashed_dataset, tmp_path, capsys
):
    import json

    own = hashed_dataset / "keypoints" / "obj_000001.json"
    out = tmp_path / "m.ckpt"
    code, _ = _train(capsys, *_quick(hashed_dataset, out, "--keypoints", str(own)))
    assert code == 0
    assert C.load_checkpoint(out)["keypoints_sha256"] == json.loads(own.read_text())["sha256"]
