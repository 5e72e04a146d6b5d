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


def test_smoke_run_writes_one_report_from_all_pieces(shared_data, tmp_path):
    # A child process: the experiment renders (GL) and trains (torch) in separate processes by design, and the
    # test process may already hold a GL context from other tests.
    out = tmp_path / "panda"
    r = subprocess.run([sys.executable, str(SCRIPT), "--smoke", "--out", str(out)], cwd=REPO,
                       capture_output=True, text=True, timeout=240)  # fmt: skip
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
