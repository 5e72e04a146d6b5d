"""The LM-O sim-to-real experiment (experiments/lmo.py): crop boxes, the prior model, piece selection, the
budgeted training loop, and the 30 s --smoke run end to end (in a subprocess: it loads GL and torch in its own
order). Tests that read shared/data skip cleanly where it is absent."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from keyloc.convert.crop import (
    bounding_sphere,
    box_corners,
    box_from_points,
    box_from_pose,
    box_iou,
    centre_distance_ratio,
)

REPO = Path(__file__).resolve().parents[1]


def test_box_from_pose_is_the_projected_sphere():
    K = np.array([[500.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    # centre (0.01, 0, 0) in the model frame, R = I, t = (0.09, -0.2, 1.0): camera centre at (0.1, -0.2, 1.0)
    box = box_from_pose(K, np.eye(3), np.array([0.09, -0.2, 1.0]), np.array([0.01, 0, 0]), 0.05)
    # u = 500 * 0.1 + 320 = 370, v = 400 * -0.2 + 240 = 160, rho = 0.05 * max(500, 400) / 1.0 = 25
    np.testing.assert_allclose(box, [345.0, 135.0, 395.0, 185.0], atol=1e-12)


def test_box_from_pose_behind_camera_is_none():
    K = np.diag([500.0, 500.0, 1.0])
    assert box_from_pose(K, np.eye(3), np.array([0, 0, -1.0]), np.zeros(3), 0.05) is None


def test_box_from_points_uses_only_valid_finite_points():
    uv = np.array([[10.0, 20.0], [30.0, 5.0], [np.nan, 1.0], [-100.0, -100.0]])
    np.testing.assert_array_equal(box_from_points(uv, np.array([1, 1, 1, 0], bool)), [10.0, 5.0, 30.0, 20.0])
    assert box_from_points(uv, np.zeros(4, bool)) is None


def test_box_iou_and_centre_distance():
    a = np.array([0.0, 0.0, 10.0, 10.0])
    b = np.array([5.0, 0.0, 15.0, 10.0])  # overlap 50 of union 150
    assert box_iou(a, b) == pytest.approx(1.0 / 3.0)
    assert box_iou(a, np.array([20.0, 20, 30, 30])) == 0.0
    # centres 5 px apart, reference half-diagonal 5*sqrt(2)
    assert centre_distance_ratio(b, a) == pytest.approx(1 / math.sqrt(2))


def test_bounding_sphere_and_corners():
    v = np.array([[0.0, 0, 0], [2, 0, 0], [0, 4, 0], [0, 0, 6]])
    c, r = bounding_sphere(v)
    np.testing.assert_allclose(c, [1, 2, 3])
    assert r == pytest.approx(math.sqrt(1 + 4 + 9))
    corners = box_corners(v)
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(corners[0], [0, 0, 0])
    np.testing.assert_allclose(corners[1], [2, 0, 0])
    np.testing.assert_allclose(corners[2], [0, 4, 0])
    np.testing.assert_allclose(corners[7], [2, 4, 6])


def _angle_deg(Ra, Rb):
    return math.degrees(math.acos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1)))


def test_prior_model_bounds_and_distribution():
    """The prior on real photos: rotation angle U[0, 5 deg] about a uniform axis, translation uniform in a 2 cm
    ball (mean radius 3/4 of 2 cm), the same draw for the same image."""
    from experiments.lmo_data import real_prior

    R = np.eye(3)
    t = np.array([0.1, 0.0, 0.8])
    angles, radii = [], []
    for im_id in range(2000):
        Rp, tp = real_prior(R, t, im_id, 9)
        angles.append(_angle_deg(Rp, R))
        radii.append(np.linalg.norm(tp - t))
    angles, radii = np.array(angles), np.array(radii)
    assert angles.max() <= 5.0 + 1e-9 and radii.max() <= 0.02 + 1e-12
    assert angles.mean() == pytest.approx(2.5, abs=0.15)  # U[0, 5]: mean 2.5, sd of the mean 0.032
    assert radii.mean() == pytest.approx(0.015, abs=0.0005)  # ball: E[r] = 3/4 R, sd of the mean 0.0001
    Rp1, tp1 = real_prior(R, t, 7, 9)
    Rp2, tp2 = real_prior(R, t, 7, 9)
    np.testing.assert_array_equal(Rp1, Rp2)
    np.testing.assert_array_equal(tp1, tp2)


def test_pieces_selection():
    from experiments.lmo import parse_minutes, parse_only, pieces

    assert len(pieces("exp1", {})) == 9
    sel = pieces("exp1", parse_only("obj=duck,seeder=fps"))
    assert sel == [{"exp": "exp1", "obj": 9, "seeder": "fps", "net": "hourglass"}]
    assert sorted(p["net"] for p in pieces("exp2", parse_only("net=pk"))) == ["pk_dream", "pk_roked"]
    assert sorted(p["net"] for p in pieces("exp2", parse_only("net=prior|constant"))) == ["constant", "prior"]
    assert [p["net"] for p in pieces("exp1", parse_only("obj=9,seeder=fps,net=hourglass_ce"))] == [
        "hourglass_ce"
    ]
    assert parse_minutes("8m") == 8 and parse_minutes("90s") == 1.5 and parse_minutes("0.5h") == 30


def test_kinect_like_degrades_or_passes_through():
    from experiments.lmo_data import kinect_like

    img = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    out = kinect_like(img, np.random.default_rng(1), p=1.0)
    assert out.shape == img.shape and out.dtype == np.uint8 and np.abs(out.astype(int) - img).mean() > 1
    assert kinect_like(img, np.random.default_rng(1), p=0.0) is img


def test_train_for_stops_at_steps_and_budget():
    import torch

    torch.set_num_threads(1)
    from nn_server.localize import make_localizer, train_for
    from nn_server.trainer import Sample

    tr = make_localizer({"batch_size": 2, "augment": False}, seed=0)
    img = np.zeros((120, 160, 3), np.uint8)
    uv = np.tile([[80.0, 60.0]], (9, 1))

    def draw(rng, bs):
        return [Sample(img, uv, np.full(9, 3)) for _ in range(bs)]

    info = train_for(tr, draw, budget_s=1e9, max_steps=2)
    assert info["steps"] == 2 and tr.step_count == 2
    assert train_for(tr, draw, budget_s=0.0)["steps"] == 0


def test_smoke_end_to_end(shared_data, tmp_path):
    """--smoke: renders, localiser, a hourglass, a PK net and the prior baseline on 2 real and 2 synthetic
    targets; the merged report holds both experiments' tables and the figures."""
    env = dict(os.environ, KEYLOC_SHARED_DATA=str(shared_data), KEYLOC_THREADS="1")
    r = subprocess.run(
        [sys.executable, "-m", "experiments.lmo", "--smoke", "--out", str(tmp_path)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    names = {p.name for p in tmp_path.iterdir()}
    assert {
        "report.md",
        "report.json",
        "fig3_pck_at_c.png",
        "fig4_precision_at_s.png",
        "exp1_pck.png",
    } <= names
    piece = json.loads((tmp_path / "pieces" / "exp1_duck_fps_hourglass.json").read_text())
    assert piece["smoke"] and piece["n_real"] == 2
    for split in ("real", "synthetic"):
        assert set(piece["eval"][split]["pnp"]) == {"O", "I", "RANSAC"}
        assert piece["eval"][split]["pnp"]["O"]["n_targets"] == 2
    prior = json.loads((tmp_path / "pieces" / "exp2_duck_fps_prior.json").read_text())
    # the prior alone is 5 deg / 2 cm off at most: its median RE and TE say so
    m = prior["eval"]["real"]["pnp"]["prior"]
    assert m["re_deg"] <= 5.0 + 1e-9 and m["te_m"] <= 0.02 + 1e-12
    report = (tmp_path / "report.md").read_text()
    assert "Experiment 1" in report and "Experiment 2" in report
