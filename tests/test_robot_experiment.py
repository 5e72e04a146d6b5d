"""experiments/panda.py: the smoke run goes end to end (data, four nets, merge) and its report is consistent."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "experiments" / "panda.py"


def _module():
    spec = importlib.util.spec_from_file_location("panda_experiment", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_only_selects_nets_by_name_or_alias():
    m = _module()
    assert m._nets("net=pk,roked") == ["pk_roked", "roked"]
    assert m._nets("net=dream_pk") == ["dream_pk"] and m._nets("data") == [] and m._nets(None) is None
    with pytest.raises(SystemExit, match="unknown net"):
        m._nets("net=hourglass")
    assert m.parse_budget("10m") == 600 and m.parse_budget("90s") == 90 and m.parse_budget("1.5h") == 5400


@pytest.fixture(scope="module")
def smoke(shared_data, tmp_path_factory):
    # A child process: the experiment renders (GL) and trains (torch) in separate processes by design, and the
    # test process may already hold a GL context from other tests.
    out = tmp_path_factory.mktemp("panda") / "panda"
    r = subprocess.run([sys.executable, str(SCRIPT), "--smoke", "--out", str(out)], cwd=REPO,
                       capture_output=True, text=True, timeout=240)  # fmt: skip
    return out, r


def test_smoke_run_writes_one_report_from_all_pieces(smoke):
    out, r = smoke
    assert r.returncode == 0, r.stderr[-2000:]
    for name in ("report.md", "report.json", "pck_curves.png", "precision_at_s.png", "add_auc.png"):
        assert (out / name).stat().st_size > 0
        assert f"wrote {out / name}" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["synthetic_only"] is True and "No real Panda photos" in (out / "report.md").read_text()
    assert set(rep["pieces"]) == {"roked", "pk_roked", "dream", "dream_pk"}
    assert {"prior", "roked", "pk_roked+FK"} <= set(rep["methods"])
    # the prior's median error, recomputed from the cached test split
    with np.load(out / "work" / "data_test.npz") as z:
        uv, prior = z["uv"].reshape(-1, 2), z["prior_uv"].reshape(-1, 2)
    w, h = rep["setup"]["width"], rep["setup"]["height"]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h)
    want = float(np.median(np.linalg.norm(prior - uv, axis=1)[inside]))
    assert rep["methods"]["prior"]["median_px"] == pytest.approx(want, rel=1e-12)
    assert len(rep["curves"]["pck"]["prior"]) == 21 and rep["curves"]["pck"]["prior"][-1] <= 1.0


def test_a_net_trained_on_the_smoke_renders_beats_the_constant_predictor_on_held_out_renders(smoke):
    # The experiment's own data and code paths (its renders with their FK priors, _samples, predict_split in image
    # px) carry a learnable signal: a tiny PK network (the experiment's ResNet-50/VGG-19 nets take 1-2 s a step here) trained for
    # 60 steps on the 6 training renders lands far closer to the 3 test renders' keypoints than the best constant
    # (each keypoint's mean training position). Measured: 4.2 px median against 32 px.
    import torch

    from nn_server.heatmaps import HeatmapSpec
    from nn_server.trainer import InputConfig, TrainConfig, Trainer

    torch.set_num_threads(1)
    out, r = smoke
    assert r.returncode == 0, r.stderr[-2000:]
    m = _module()
    s = m.SMOKE
    train, test = (m.load_split(out / "work" / f"data_{sp}.npz") for sp in ("train", "test"))

    def inside(uv):
        return (uv[..., 0] >= 0) & (uv[..., 0] <= s.width) & (uv[..., 1] >= 0) & (uv[..., 1] <= s.height)

    k = train["uv"].shape[1]
    const = np.array([train["uv"][:, j][inside(train["uv"][:, j])].mean(axis=0) for j in range(k)])
    torch.manual_seed(0)
    tr = Trainer(
        {"name": "hourglass", "num_keypoints": k, "features": 16, "depth": 2, "prior_channels": True},
        InputConfig(s.in_h, s.in_w),
        HeatmapSpec(4, 4.0),
        TrainConfig(batch_size=4, lr=3e-3, schedule="cosine", total_steps=60, augment=False, bf16="off",
                    channels_last="off"),
    )  # fmt: skip
    samples = m._samples(train, with_prior=True)
    rng = np.random.default_rng(0)
    for _ in range(60):
        tr.train_on([samples[j] for j in rng.choice(len(samples), 4, replace=False)])
    pred = m.predict_split(tr, test, t=s.mc_t)["uv"]
    ok = inside(test["uv"])
    net = np.median(np.linalg.norm(pred - test["uv"], axis=-1)[ok])
    constant = np.median(np.linalg.norm(const[None] - test["uv"], axis=-1)[ok])
    assert constant > 15.0  # the held-out poses differ from the training ones
    assert net < 0.4 * constant, (net, constant)
