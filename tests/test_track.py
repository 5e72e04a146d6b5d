"""Tracking (keyloc/track/): the filter fed by keyloc's own PnP covariances, on a real rendered sequence.

The sequence is rendered by keyloc.track.sequence (the bundled object moving, a panel hiding it fully for a few
frames); the keypoint measurements are its ground-truth projections of the keypoints visible in the render
(vis 3), with Gaussian noise of known 2x2 covariances drawn per frame, so keyloc's PnP (keyloc.convert.estimate,
in process) gives poses whose cov6 is right by construction, and the tracker runs as `keyloc track` runs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from _control_common import write_keypoints

from keyloc.control.randomize import RandomizationConfig
from keyloc.convert.estimate import EstimateConfig, PnPSpec, solve_in_process
from keyloc.formats.bop_reader import Dataset
from keyloc.mesh import load_mesh
from keyloc.score.pose_error import add
from keyloc.track import filter as F
from keyloc.track.sequence import OccluderEvent, SequenceConfig, render_sequence
from keyloc.track.tracker import TrackConfig, Tracker
from tests.conftest import REPO

MESH = REPO / "keyloc/assets/default_object/default_object.obj"
N_FRAMES = 48
HIDDEN_START = 30  # the panel starts covering here (fully hidden ~3 frames later)
SIGMA_PX = (1.5, 0.8)  # keypoint noise standard deviations along a random axis and across it


@dataclass
class Sequence:
    frames: list  # per frame (uv [K, 2], vis [K], R, t, visib_fract) of the ground truth
    K: np.ndarray
    size: tuple[int, int]
    xyz: np.ndarray  # the keypoint set (m)
    hull: np.ndarray
    pts: np.ndarray  # the mesh's vertices (m), for ADD
    root: Path  # the rendered BOP folder


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """The rendered sequence (Sequence)."""
    root = tmp_path_factory.mktemp("track")
    lm = load_mesh(MESH, "auto")
    pts, _ = trimesh.sample.sample_surface_even(lm.mesh, 10, seed=5)
    kp_file = write_keypoints(root / "kp.json", lm, np.asarray(pts, np.float64))
    cfg = SequenceConfig(
        n_frames=N_FRAMES, static_s=0.0, yaw_rate=1.2, amplitude_m=(0.05, 0.03, 0.04), motion_hz=(0.6, 0.8, 0.5),
        occluders=(OccluderEvent("full", start=HIDDEN_START, full_frames=6),), noise_sigma=0.0,
    )  # fmt: skip
    rc = RandomizationConfig(
        width=320, height=240, fx=307.5, fy=307.5, cx=159.5, cy=119.5, rotation_mode="upright"
    )
    render_sequence(MESH, kp_file, root / "seq", cfg, rc)
    ds = Dataset(root / "seq", "test")
    frames = []
    for s, i in ds.frames():
        inst = ds.frame(s, i).instances[0]
        frames.append((inst.uv, inst.vis, inst.R, inst.t, inst.visib_fract))
    K = ds.frame(*ds.frames()[0]).K
    xyz = ds.keypoints_xyz(1)
    hull = np.asarray(lm.mesh.convex_hull.vertices, np.float64)
    return Sequence(frames, K, (320, 240), xyz, hull, lm.mesh.vertices, root / "seq")


def measurement_covariances(n: int, rng: np.random.Generator) -> np.ndarray:
    """[n, 2, 2] covariances with standard deviations SIGMA_PX along a random direction and across it."""
    a = rng.uniform(0, np.pi, n)
    V = np.stack([np.stack([np.cos(a), np.sin(a)], -1), np.stack([-np.sin(a), np.cos(a)], -1)], -1)
    D = np.diag(np.square(SIGMA_PX))
    return V @ D @ np.transpose(V, (0, 2, 1))


def keypoints_of(frame, rng: np.random.Generator):
    """The `keypoints(box)` callable of estimate: the visible keypoints' GT uv plus noise of known covariance;
    the object hidden (fewer than 4 visible): not found."""
    uv_gt, vis = frame[0], frame[1]
    cov = measurement_covariances(len(uv_gt), rng)
    noise = np.einsum("kij,kj->ki", np.linalg.cholesky(cov), rng.standard_normal((len(uv_gt), 2)))
    visible = vis == 3

    def keypoints(box):
        if visible.sum() < 4:
            return {"found": False, "reason": "object hidden", "localizer_score": 0.0}
        return {"found": True, "uv": uv_gt + noise, "cov": cov, "score": visible.astype(float), "box": box,
                "localizer_score": 1.0}  # fmt: skip

    return keypoints


def run_track(sequence, cov_scale: float = 1.0, seed: int = 0):
    frames, K, size, xyz, hull = sequence.frames, sequence.K, sequence.size, sequence.xyz, sequence.hull
    est_cfg = EstimateConfig(PnPSpec("epnp_iterative", refine="weighted"), min_score=0.5)
    tcfg = TrackConfig(
        fps=30.0,
        lost_after=20,
        search_after=20,
        use_confidence=False,
        filter=F.FilterConfig(cov_scale=cov_scale),
    )
    tracker = Tracker(xyz, K, size, est_cfg, hull, tcfg)
    solve = solve_in_process(xyz, K)
    rng = np.random.default_rng(seed)
    return [tracker.step(keypoints_of(f, rng), solve) for f in frames]


def test_tracked_poses_are_closer_to_ground_truth_than_per_frame_ones(sequence):
    frames, pts = sequence.frames, sequence.pts
    track = run_track(sequence)
    both = [i for i, fr in enumerate(track) if fr.measured is not None and fr.status == "updated"]
    assert len(both) >= 25
    err_filtered = [add(track[i].R, track[i].t, frames[i][2], frames[i][3], pts) for i in both]
    err_measured = [
        add(
            np.asarray(track[i].measured["R"]),
            np.asarray(track[i].measured["t"]),
            frames[i][2],
            frames[i][3],
            pts,
        )
        for i in both
    ]
    assert np.mean(err_filtered) < 0.8 * np.mean(err_measured)


def test_a_hidden_frame_keeps_the_prediction_and_grows_the_covariance(sequence):
    frames, pts = sequence.frames, sequence.pts
    track = run_track(sequence)
    hidden = [i for i, f in enumerate(frames) if f[4] == 0.0]
    assert hidden and hidden[0] > HIDDEN_START
    h = hidden[0]
    before, fr = track[h - 1], track[h]
    assert fr.status == "predicted" and fr.box_source == "prediction" and not fr.accepted
    assert fr.R is not None and add(fr.R, fr.t, frames[h][2], frames[h][3], pts) < 0.005
    assert np.trace(fr.cov6) > np.trace(before.cov6)
    traces = [np.trace(track[i].cov6) for i in hidden]
    assert all(b > a for a, b in zip(traces, traces[1:], strict=False))


def test_nees_check_passes_with_keylocs_covariance_and_fails_with_one_ten_times_too_small(sequence):
    frames = sequence.frames

    def mean_nees(cov_scale):
        track = run_track(sequence, cov_scale)
        ne = [F.nees(frames[i][2], frames[i][3], fr.R, fr.t, fr.cov6) for i, fr in enumerate(track)
              if fr.R is not None and i >= 3]  # fmt: skip
        return F.nees_check(ne)

    m1, ok1 = mean_nees(1.0)
    m01, ok01 = mean_nees(0.1)
    assert ok1, m1
    assert not ok01 and m01 > F.NEES_BAND[1], m01


def test_predict_moves_the_pose_by_the_velocity_and_update_of_the_same_pose_keeps_it():
    R0 = cv2.Rodrigues(np.array([0.3, -0.2, 0.9]))[0]
    t0 = np.array([0.01, -0.02, 0.35])
    st = F.initial_state(R0, t0, np.eye(6) * 1e-4, F.FilterConfig())
    st.w[:] = [0.0, 0.0, 1.5]
    st.v[:] = [0.03, 0.0, -0.06]
    dt = 0.1
    p = F.predict(st, dt, F.FilterConfig())
    expected_R = cv2.Rodrigues(np.array([0.0, 0.0, 0.15]))[0] @ R0
    np.testing.assert_allclose(p.R, expected_R, atol=1e-12)
    np.testing.assert_allclose(p.t, t0 + dt * np.array([0.03, 0.0, -0.06]), atol=1e-15)
    u, nis, ok = F.update(p, p.R, p.t, np.eye(6) * 1e-4, F.FilterConfig())
    assert ok and nis == 0.0
    np.testing.assert_allclose(u.R, p.R, atol=1e-15)
    assert np.trace(u.cov6) < np.trace(p.cov6)


TINY = {
    "crop_size": 64,
    "localizer_hw": [60, 80],
    "keypoint_model": {"name": "cropnet", "stem": 16, "widths": [16, 32, 48], "decoder": 24},
    "localizer_model": {"name": "centernet", "stem": 8, "widths": [12, 24, 32], "decoder": 16},
}


def test_keyloc_track_over_the_services_writes_one_record_per_frame(sequence, tmp_path):
    """An untrained two-stage model through both services: its localiser finds nothing (CenterNet's prior score
    0.10 is under min_score 0.2), so every frame is "lost", and the files still hold every frame with the GT."""
    import csv
    import json
    import subprocess
    import sys

    from clients.stream import object_geometry
    from keyloc.track.metrics import CSV_COLUMNS
    from nn_server.two_stage.model import ObjectGeometry, TwoStage, TwoStageConfig

    root = sequence.root
    kp = json.loads((root / "keypoints" / "obj_000001.json").read_text())
    lm = load_mesh(MESH, "auto")
    names = [k["name"] for k in kp["keypoints"]]
    xyz = np.array([k["xyz"] for k in kp["keypoints"]])
    model = TwoStage(
        TwoStageConfig.from_dict(TINY), names, kp["sha256"], xyz, ObjectGeometry(**object_geometry(lm))
    )
    model_path = model.save(tmp_path / "untrained.pt")
    out = tmp_path / "track"
    cmd = [sys.executable, "-m", "clients.cli", "track", "--model", str(model_path), "--images", str(root),
           "--out", str(out), "--mc", "1", "--max-frames", "6"]  # fmt: skip
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "track.json").read_text())
    assert [f["index"] for f in res["frames"]] == list(range(6))
    assert {f["status"] for f in res["frames"]} == {"lost"} and all(f["R"] is None for f in res["frames"])
    assert res["summary"]["add_recall"] == 0.0
    with open(out / "track.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_COLUMNS and [int(x["frame"]) for x in rows] == list(range(6))
    np.testing.assert_allclose(
        [float(x["gt_tz"]) for x in rows], [fr[3][2] for fr in sequence.frames[:6]], atol=1e-8
    )
    assert (out / "contact_sheet.png").exists() and (out / "track.png").exists()


def test_a_bad_filter_setting_names_its_field():
    with pytest.raises(ValueError, match="FilterConfig.cov_scale"):
        F.FilterConfig(cov_scale=0.0)
    with pytest.raises(ValueError, match="TrackConfig.lost_after"):
        TrackConfig(lost_after=0)
