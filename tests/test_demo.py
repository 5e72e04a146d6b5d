"""`keyloc demo` end to end, short: the tiny preset, a minute of training, through real services.

The demo starts the services itself (as `make demo` does), so this exercises the whole chain: the bundled object,
the scene services' load_mesh/seed/render_pool, the NN service's two-stage training from the pool, held-out and
validation renders, the settings and calibration chosen on validation, localiser -> crop -> MC dropout -> PnP,
scoring and the report. The accuracy checks compare the model with predictors that ignore the image, computed
here from the files the demo wrote.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from keyloc.formats.bop_reader import Dataset

REPO = Path(__file__).resolve().parents[1]
ARTEFACTS = (
    "report.md",
    "metrics.json",
    "keypoints.png",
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
# enough held-out poses (about 20 wrong and 35 correct after 1.5 minutes) for the confidence's flag rates to
# separate reliably, and validation poses to fit it on
N_HELDOUT = 60
N_VALIDATION = 48


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("demo")
    env = dict(os.environ, KEYLOC_THREADS="1", LP_NUM_THREADS="1", PYOPENGL_PLATFORM="egl")
    cmd = [sys.executable, "-m", "clients.cli", "demo", "--net", "tiny", "--minutes", "1.5"]
    cmd += [
        "--heldout",
        str(N_HELDOUT),
        "--validation",
        str(N_VALIDATION),
        "--mc",
        "8",
        "--out",
        str(out),
        "--no-progress",
    ]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"demo failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return out, proc


def test_every_artefact_is_written_and_printed(demo_run):
    out, proc = demo_run
    for name in ARTEFACTS:
        p = out / name
        assert p.is_file() and p.stat().st_size > 0, f"{name} missing or empty"
    for name in ARTEFACTS[:10]:
        assert f"wrote {out / name}" in proc.stdout
    assert f"report: {out / 'report.md'}" in proc.stdout
    assert "PCK@5px visible" in proc.stdout


def test_metrics_json_parses_and_agrees_with_the_evaluation(demo_run):
    out, _ = demo_run
    m = json.loads((out / "metrics.json").read_text())  # strict JSON: NaN would not parse into a float here
    ev = json.loads((out / "evaluation" / "metrics.json").read_text())
    assert m["format"] == "keyloc.demo" and m["version"] == 2
    agg = next(iter(ev["runs"].values()))["aggregate"]
    assert m["results"]["add_0.1d"] == agg["recall"]["add_0.1d"]
    assert m["results"]["n_frames"] == N_HELDOUT == ev["n_targets"]
    stages = m["training"]["stages"]
    assert stages["keypoints"]["step"] > 0 and stages["localizer"]["step"] > 0
    for step in ("services", "seed", "render", "train", "validate", "evaluate", "total"):
        assert m["timing_s"][step] >= 0
    assert m["chosen_on_validation"]["decoder"] in ("dark", "local")


def _per_keypoint(out: Path):
    """The model's per-keypoint errors and squared Mahalanobis distances (from the evaluation), with the
    held-out ground truth (from the dataset)."""
    ev = json.loads((out / "evaluation" / "metrics.json").read_text())
    per = next(iter(ev["runs"].values()))["per_target"]
    ds = Dataset(out / "heldout", "test")
    err, d2, uv, vis = [], [], [], []
    for t in per:
        inst = ds.frame(t["scene_id"], t["im_id"]).instances[0]
        err.append([np.inf if e is None else e for e in t["kp_err_px"]])
        d2.append([np.nan if d is None else d for d in t["kp_d2"]])
        uv.append(inst.uv)
        vis.append(inst.vis)
    return tuple(np.array(x, np.float64) for x in (err, d2, uv, vis))


def test_the_model_beats_predictors_that_ignore_the_image(demo_run):
    out, _ = demo_run
    from keyloc.formats.pool import Pool

    err, _, uv_gt, vis = _per_keypoint(out)
    inframe = vis != 0
    pool = Pool(out / "pool")
    pool_uv = np.array([pool.record(i)["uv"] for i in range(len(pool))])
    pool_in = np.array([np.asarray(pool.record(i)["vis"]) != 0 for i in range(len(pool))])
    const = (pool_uv * pool_in[..., None]).sum(0) / np.maximum(pool_in.sum(0), 1)[:, None]
    pck = {
        "model": float((err[inframe] <= 10).mean()),
        "constant": float((np.linalg.norm(uv_gt - const, axis=-1)[inframe] <= 10).mean()),
        # each frame given another frame's ground truth: right where objects usually are, wrong about this one
        "shuffled": float((np.linalg.norm(np.roll(uv_gt, 1, axis=0) - uv_gt, axis=-1)[inframe] <= 10).mean()),
    }
    print(f"PCK@10 {pck}")
    m = json.loads((out / "metrics.json").read_text())["results"]
    assert pck["model"] == pytest.approx(m["pck10_inframe"])
    assert pck["constant"] == pytest.approx(m["pck10_constant_inframe"])
    assert pck["shuffled"] == pytest.approx(m["pck10_shuffled_inframe"])
    # measured on the 2-core machine: model about 0.5 after 1.5 min; constant and shuffled under 0.02
    assert pck["model"] >= 0.2, pck
    assert pck["model"] >= 5 * max(pck["constant"], pck["shuffled"], 0.01), pck


def test_calibrated_coverage_is_near_the_gaussian_ideal_at_one_and_two_sigma(demo_run):
    out, _ = demo_run
    _, d2, _, vis = _per_keypoint(out)
    found = (vis != 0) & np.isfinite(d2)
    assert found.sum() >= 100
    cov = {s: float((d2[found] <= s * s).mean()) for s in (1.0, 2.0)}
    ideal = {s: 1 - np.exp(-0.5 * s * s) for s in (1.0, 2.0)}  # 0.393, 0.865
    print(f"coverage {cov}, ideal {ideal}")
    # an infinitely wide covariance covers everything (1.0, 1.0), a zero one nothing (0, 0): both fail here.
    # The calibration matches s = 1; beyond it a network's errors have heavier tails than a Gaussian (measured
    # with the tiny preset: 0.39 at s = 1, 0.70 at s = 2)
    assert abs(cov[1.0] - ideal[1.0]) <= 0.2, cov
    assert 0.55 <= cov[2.0] <= 0.95, cov
    m = json.loads((out / "metrics.json").read_text())
    assert m["results"]["coverage_inframe"][0] == pytest.approx(cov[1.0])
    cal = m["chosen_on_validation"]["calibration"]
    assert cal["n_keypoints"] > 0 and all(k > 0 for k in cal["softmax_bins"]["scales"])


def test_the_covariances_follow_the_error_from_one_visibility_class_to_the_next(demo_run):
    # One scale fitted at s = 1 makes any covariance, a constant one too, cover 39 % of all keypoints; only a
    # covariance that grows with the error covers about 39 % (and 86 % at s = 2) of the visible AND the occluded.
    out, _ = demo_run
    err, d2, _, vis = _per_keypoint(out)
    err, d2, vis = err.ravel(), d2.ravel(), vis.ravel()
    inframe = (vis != 0) & np.isfinite(err)
    # the best constant isotropic covariance, its scale matched at s = 1 on these very keypoints
    sigma2 = np.quantile((err[inframe]) ** 2, 1 - np.exp(-0.5), method="inverted_cdf")
    d2_const = err**2 / sigma2

    def coverage_error(dd):
        devs = []
        for code in (3, 1, 2):
            m = (vis == code) & np.isfinite(dd)
            if m.sum() >= 20:
                devs += [abs(float((dd[m] <= s * s).mean()) - (1 - np.exp(-0.5 * s * s))) for s in (1.0, 2.0)]
        return float(np.mean(devs))

    model, const = coverage_error(d2), coverage_error(d2_const)
    print(f"coverage error over classes and s = 1, 2: model {model:.3f}, best constant {const:.3f}")
    r = json.loads((out / "metrics.json").read_text())["results"]
    assert r["coverage_class_error"] == pytest.approx(model)
    assert r["coverage_class_error_constant"] == pytest.approx(const)
    # measured with the tiny preset: 0.109 against 0.257 and 0.095 against 0.233
    assert model <= 0.7 * const, (model, const)


def test_the_poses_are_floored_and_the_confidence_flags_wrong_poses_no_less_often_than_correct_ones(demo_run):
    out, _ = demo_run
    ev = json.loads((out / "evaluation" / "metrics.json").read_text())
    run = next(iter(ev["runs"].values()))
    diameter = ev["diameters_m"][0]
    posed = [t for t in run["per_target"] if t["success"]]
    correct = [t["add_m"] < 0.1 * diameter for t in posed]
    valid = [bool(t["confidence"]["valid"]) for t in posed]
    add_recall = sum(correct) / len(run["per_target"])
    # measured with the tiny preset: ADD 0.4-0.57 after 1.5 minutes
    assert add_recall >= 0.2, add_recall
    flagged_wrong = [not v for v, c in zip(valid, correct) if not c]
    flagged_right = [not v for v, c in zip(valid, correct) if c]
    assert len(flagged_wrong) >= 3 and len(flagged_right) >= 3, (len(flagged_wrong), len(flagged_right))
    rate_wrong, rate_right = np.mean(flagged_wrong), np.mean(flagged_right)
    print(
        f"flagged: {rate_wrong:.2f} of {len(flagged_wrong)} wrong, {rate_right:.2f} of {len(flagged_right)} correct"
    )
    # At least as often, not strictly more: after 1.5 minutes most wrong poses are near misses (ADD just above
    # 0.1 d) and the tiny model's confidence separates them only weakly (measured: 0.40 against 0.06, 0.32
    # against 0.08, 0.06 against 0.00), so a strict order would fail by chance; the 7.5-minute demo's report
    # carries the figures against the goal.
    assert rate_wrong >= rate_right, (rate_wrong, rate_right)
    r = json.loads((out / "metrics.json").read_text())["results"]
    assert r["confidence_wrong_flagged"] == pytest.approx(rate_wrong)
    assert r["confidence_correct_kept"] == pytest.approx(1 - rate_right)
