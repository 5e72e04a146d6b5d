"""`keyloc demo` end to end, short: tiny model, one minute of streamed training, through real services.

The demo starts both services itself (as `make demo` does), so this exercises the whole chain: the bundled
object, the scene service's load_mesh/seed/render/project, streaming into the NN service's trainer, held-out
renders, calibration, MC-dropout predict, PnP, scoring and the report.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scene_server.camera import project
from scene_server.control.bop_reader import Dataset
from scene_server.control.randomize import RandomizationConfig, sample_frame

REPO = Path(__file__).resolve().parents[1]
ARTEFACTS = (
    "report.md",
    "metrics.json",
    "keypoints.png",
    "loss.png",
    "contact_sheet.png",
    "pck_at_c.png",
    "precision_at_s.png",
    "add_accuracy.png",
    "model.pt",
    "keypoints_fps.json",
    "keypoints_surf.json",
    "evaluation/metrics.json",
    "evaluation/report.md",
    "evaluation/estimates.csv",
)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("demo")
    env = dict(os.environ, KEYLOC_THREADS="1", LP_NUM_THREADS="1", PYOPENGL_PLATFORM="egl")
    # 1.5 min: the 1-minute runs scored 4-7 of 300 keypoints at PCK@10 (constant: 0), a thin margin
    cmd = [sys.executable, "-m", "clients.cli", "demo", "--net", "tiny", "--minutes", "1.5"]
    cmd += ["--heldout", "30", "--calib", "12", "--mc", "8", "--out", str(out), "--no-progress"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=420)
    assert proc.returncode == 0, f"demo failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return out, proc


def test_every_artefact_is_written_and_printed(demo_run):
    out, proc = demo_run
    for name in ARTEFACTS:
        p = out / name
        assert p.is_file() and p.stat().st_size > 0, f"{name} missing or empty"
    for name in ARTEFACTS[:11]:
        assert f"wrote {out / name}" in proc.stdout
    assert f"report: {out / 'report.md'}" in proc.stdout
    assert "PCK@5px visible" in proc.stdout


def test_metrics_json_parses_and_agrees_with_the_evaluation(demo_run):
    out, _ = demo_run
    m = json.loads((out / "metrics.json").read_text())  # strict JSON: NaN would not parse into a float here
    ev = json.loads((out / "evaluation" / "metrics.json").read_text())
    assert m["format"] == "keyloc.demo"
    agg = next(iter(ev["runs"].values()))["aggregate"]
    assert m["results"]["add_0.1d"] == agg["recall"]["add_0.1d"]
    assert m["results"]["n_frames"] == 30 == ev["n_targets"]
    assert m["training"]["frames_sent"] > 0 and m["training"]["steps"] > 0
    for step in ("services", "seed", "stream", "render_eval", "calibrate", "evaluate", "total"):
        assert m["timing_s"][step] >= 0


def _errors_and_gt(out: Path):
    """Per-keypoint errors of the model (from the evaluation) and the held-out GT (from the dataset)."""
    ev = json.loads((out / "evaluation" / "metrics.json").read_text())
    per = next(iter(ev["runs"].values()))["per_target"]
    ds = Dataset(out / "heldout", "test")
    err, uv_gt = [], []
    for t in per:
        inst = ds.frame(t["scene_id"], t["im_id"]).instances[0]
        err.append([np.inf if e is None else e for e in t["kp_err_px"]])
        uv_gt.append(inst.uv)
    return np.array(err, np.float64), np.array(uv_gt, np.float64)


def test_pck10_is_at_least_twice_a_constant_predictor(demo_run):
    out, _ = demo_run
    m = json.loads((out / "metrics.json").read_text())
    tr = m["training"]
    kp = np.array([k["xyz"] for k in json.loads((out / "keypoints_fps.json").read_text())["keypoints"]])
    cfg = RandomizationConfig.from_json(tr["randomization"])
    # the constant predictor, computed here from the training frames' own poses: each keypoint at its mean
    # in-image location over the frames that were streamed
    total, count = np.zeros((len(kp), 2)), np.zeros(len(kp))
    for i in range(tr["frames_sent"]):
        fp = sample_frame(cfg, tr["seed"], i)
        uv, z = project(kp, fp.K_array(), *fp.pose())
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cfg.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= cfg.height)
        total[ok] += uv[ok]
        count[ok] += 1
    const = total / np.maximum(count, 1)[:, None]
    err, uv_gt = _errors_and_gt(out)
    inside = (
        (uv_gt[..., 0] >= 0)
        & (uv_gt[..., 0] <= cfg.width)
        & (uv_gt[..., 1] >= 0)
        & (uv_gt[..., 1] <= cfg.height)
    )
    pck_model = (err[inside] <= 10).mean()
    pck_const = (np.linalg.norm(uv_gt - const[None], axis=-1)[inside] <= 10).mean()
    assert pck_model == pytest.approx(m["results"]["pck10_inframe"])
    assert pck_const == pytest.approx(m["results"]["pck10_constant_inframe"])
    assert pck_model >= 2 * pck_const and pck_model > 0, (pck_model, pck_const)


def test_calibrated_coverage_at_two_sigma_is_plausible(demo_run):
    out, _ = demo_run
    m = json.loads((out / "metrics.json").read_text())
    ev = json.loads((out / "evaluation" / "metrics.json").read_text())
    ps = next(iter(ev["runs"].values()))["aggregate"]["keypoints"]["precision_at_s"]
    cov2 = ps["chi2"][ps["s"].index(2.0)]
    assert cov2 == m["results"]["coverage_s2"]
    assert 0.5 <= cov2 <= 1.0
    assert m["calibration"]["scale"] > 0 and m["calibration"]["n_keypoints"] > 0
