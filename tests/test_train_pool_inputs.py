"""`keyloc train --pool` checks its inputs before anything starts (clients/cmd_train.py, clients/train_pool.py):
a validation set of another keypoint set, mesh or units, a --validation that is no keyloc dataset with a test
split, a --minutes that is not a positive budget and a --keypoints that is not the pool's set are each one line
naming the flag, exit code 2, and nothing written; while it trains it prints a progress line."""

from __future__ import annotations

import argparse
import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from keyloc.assets import default_object_path

TINY = {
    "crop_size": 48,
    "localizer_hw": [48, 64],
    "keypoint_model": {"name": "cropnet", "stem": 16, "widths": [16, 32, 48], "decoder": 24},
    "localizer_model": {"name": "centernet", "stem": 8, "widths": [12, 24, 32], "decoder": 16},
}


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    """A pool of 8 views made with keypoint set A, validation sets (2 test frames) made with A and with B."""
    from keyloc.control.generate import generate
    from keyloc.control.pool import PoolSpec, ViewRenderer, pool_manifest
    from keyloc.control.randomize import RandomizationConfig, for_mesh
    from keyloc.formats.pool import write_manifest
    from keyloc.mesh import load_mesh
    from tests._control_common import write_keypoints

    tmp = tmp_path_factory.mktemp("train_pool_inputs")
    lm = load_mesh(default_object_path(), "m")
    kp_a = write_keypoints(tmp / "kp_a.json", lm, lm.mesh.vertices[::16])
    kp_b = write_keypoints(tmp / "kp_b.json", lm, lm.mesh.vertices[1::16])
    json_a, json_b = (json.loads(p.read_text()) for p in (kp_a, kp_b))
    cfg = for_mesh(RandomizationConfig(width=160, height=120, fx=160.0, fy=160.0, cx=79.5, cy=59.5,
                                       distance_range_m=(0.25, 0.35)), lm.mesh)  # fmt: skip
    pool = tmp / "pool"
    spec = PoolSpec(lm.sha256, lm.units_chosen, json_a["sha256"], cfg.to_json(), 0)
    write_manifest(pool, pool_manifest(spec, 8, lm, json_a, "test"), json_a)
    vr = ViewRenderer(lm.mesh, np.array([k["xyz"] for k in json_a["keypoints"]]), cfg, 0)
    vr.shard(pool, 0, 8)
    vr.close()
    for name, kp in (("val_a", kp_a), ("val_b", kp_b)):
        generate(default_object_path(), kp, 2, tmp / name, seed=1, config=cfg, units="m", split="test",
                 progress=False)  # fmt: skip
    (tmp / "ts.json").write_text(json.dumps(TINY))
    return SimpleNamespace(
        tmp=tmp, pool=pool, kp_a=kp_a, kp_b=kp_b, sha_a=json_a["sha256"], sha_b=json_b["sha256"],
        val_a=tmp / "val_a", val_b=tmp / "val_b", two_stage=tmp / "ts.json", mesh_sha=lm.sha256,
    )  # fmt: skip


def _train(capsys, argv) -> tuple[int, list[str]]:
    from clients.cmd_train import main

    code = main([str(a) for a in argv])
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    return code, lines


def _pool(sets, out, *extra) -> list:
    return ["--pool", sets.pool, "--out", out, "--two-stage", sets.two_stage, *extra]


def _refused(code: int, lines: list[str], flag: str) -> str:
    assert code == 2, lines
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"keyloc train: error: argument {flag}: "), lines
    return lines[0]


def test_a_validation_set_of_another_keypoint_set_is_refused_before_training(sets, tmp_path, capsys):
    out = tmp_path / "m.pt"
    code, lines = _train(capsys, _pool(sets, out, "--minutes", "0.02", "--validation", sets.val_b))
    line = _refused(code, lines, "--validation")
    assert "keypoints_sha256" in line and sets.sha_a in line and sets.sha_b in line
    assert not out.exists()


@pytest.mark.parametrize("field, value", [("mesh_sha256", "0" * 64), ("units", "mm")])
def test_a_validation_set_of_another_mesh_or_units_is_refused(sets, tmp_path, capsys, field, value):
    val = tmp_path / "val"
    shutil.copytree(sets.val_a, val)
    m = json.loads((val / "manifest.json").read_text())
    pool_value = m["identity"][field]
    m["identity"][field] = value
    (val / "manifest.json").write_text(json.dumps(m))
    out = tmp_path / "m.pt"
    code, lines = _train(capsys, _pool(sets, out, "--minutes", "0.02", "--validation", val))
    line = _refused(code, lines, "--validation")
    assert field in line and value in line and pool_value in line
    assert not out.exists()


@pytest.mark.parametrize("kind", ["missing", "empty", "a pool", "no test split"])
def test_a_validation_folder_that_is_no_keyloc_test_set_is_refused_before_training(
    sets, tmp_path, capsys, kind
):
    val = {"missing": tmp_path / "typo", "empty": tmp_path / "empty", "a pool": sets.pool}.get(kind)
    if kind == "empty":
        val.mkdir()
    if kind == "no test split":
        val = tmp_path / "val"
        shutil.copytree(sets.val_a, val)
        (val / "test").rename(val / "train")
    out = tmp_path / "m.pt"
    code, lines = _train(capsys, _pool(sets, out, "--minutes", "0.02", "--validation", val))
    line = _refused(code, lines, "--validation")
    assert str(val) in line
    if kind == "no test split":
        assert "test" in line
    assert not out.exists()


@pytest.mark.parametrize("minutes", ["0", "-1", "nan", "inf", None])
def test_a_budget_that_is_not_a_positive_number_of_minutes_is_refused(sets, tmp_path, capsys, minutes):
    out = tmp_path / "m.pt"
    code, lines = _train(capsys, _pool(sets, out, *(["--minutes", minutes] if minutes else [])))
    _refused(code, lines, "--minutes")
    assert not out.exists()


def test_a_negative_budget_is_refused_for_a_dataset_too(sets, tmp_path, capsys):
    out = tmp_path / "m.ckpt"
    code, lines = _train(capsys, ["--dataset", sets.val_a, "--out", out, "--minutes", "-1"])
    _refused(code, lines, "--minutes")
    assert not out.exists()


def test_validation_is_refused_with_a_dataset(sets, tmp_path, capsys):
    out = tmp_path / "m.ckpt"
    argv = ["--dataset", sets.val_a, "--validation", sets.val_a, "--out", out, "--steps", "1"]
    code, lines = _train(capsys, [*argv, "--input", "64x64", "--calibrate-mc", "0"])
    _refused(code, lines, "--validation")
    assert not out.exists()


def test_keypoints_of_another_set_are_refused_with_a_pool(sets, tmp_path, capsys):
    out = tmp_path / "m.pt"
    code, lines = _train(capsys, _pool(sets, out, "--minutes", "0.02", "--keypoints", sets.kp_b))
    line = _refused(code, lines, "--keypoints")
    assert sets.sha_a in line and sets.sha_b in line
    assert not out.exists()


def test_the_pools_own_keypoints_and_a_validation_set_of_the_pool_pass_the_checks(sets, tmp_path):
    from clients.cmd_train import _add_args
    from clients.train_pool import check_pool_inputs

    p = argparse.ArgumentParser()
    _add_args(p)
    argv = _pool(
        sets, tmp_path / "m.pt", "--minutes", "0.5", "--keypoints", sets.kp_a, "--validation", sets.val_a
    )
    assert check_pool_inputs(p.parse_args([str(a) for a in argv])) is None


def _status(k: int) -> dict:
    return {
        "error": None,
        "stages": {
            "keypoints": {
                "step": 10 * k,
                "steps_per_s": 4.0,
                "loss": 0.5,
                "loss_ema": 0.25,
                "elapsed_s": 2.0 * k,
                "budget_s": 60.0,
            },  # fmt: skip
            "localizer": {
                "step": 5 * k,
                "steps_per_s": None,
                "loss": None,
                "loss_ema": None,
                "elapsed_s": min(2.0 * k, 24.0),
                "budget_s": 24.0,
            },  # fmt: skip
        },
    }


def test_the_progress_line_names_each_stages_steps_rate_loss_and_the_time_left():
    from clients.train_pool import progress_line

    line = progress_line(_status(12))
    assert line.startswith("train: ")
    assert "keypoints 120 steps, 4.00 steps/s, loss 0.25" in line
    assert "localizer 60 steps" in line and "done" in line
    assert "36 s left" in line  # the keypoint stage: 60 - 24 s


def test_training_prints_a_progress_line_every_interval_and_saves():
    from clients.train_pool import watch

    class Session:
        polls, saved = 0, 0

        def running(self):
            return self.polls < 12

        def status(self):
            self.polls += 1
            return _status(self.polls)

        def save(self, out):
            self.saved += 1

    lines: list[str] = []
    s = Session()
    assert watch(s, "m.pt", save_every=0.02, progress_every=0.02, log=lines.append, poll_s=0.01) is None
    assert 2 <= len(lines) <= 12 and all(" left" in ln and "keypoints" in ln for ln in lines)
    assert s.saved >= 2
