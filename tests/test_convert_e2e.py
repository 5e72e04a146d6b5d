"""End to end through real services: `keyloc predict --json` and `keyloc evaluate` on a tiny trained model and a
small rendered dataset, and `keyloc predict` on the real LINEMOD cat photo."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torchvision.models  # noqa: F401  before any EGL context: importing it (triton) after one segfaults
import trimesh

from keyloc.convert.pnp import solve_pnp
from keyloc.convert.symmetry import identity_only
from keyloc.formats.bop_csv import read_bop_csv
from keyloc.score import pose_error as pe
from keyloc.score.recall import Model, average_recall, load_bop_scene
from tests.conftest import REPO

CAM = {"K": [[140.0, 0.0, 63.5], [0.0, 140.0, 47.5], [0.0, 0.0, 1.0]], "width": 128, "height": 96}


def _keyloc(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "clients.cli", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=timeout,
    )


def _asymmetric_object() -> trimesh.Trimesh:
    a = trimesh.creation.box(extents=(0.06, 0.04, 0.03))
    b = trimesh.creation.box(extents=(0.02, 0.05, 0.05))
    b.apply_translation((0.035, 0.01, 0.01))
    m = trimesh.util.concatenate([a, b])
    colors = np.where(m.vertices[:, :1] > 0.02, [[200, 60, 40, 255]], [[60, 140, 210, 255]]).astype(np.uint8)
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=colors)
    return m


def _keypoint_file(path: Path, mesh_path: Path, xyz: np.ndarray, units: str, source: str) -> Path:
    from keyloc.keypoints import Keypoint, KeypointSet, MeshRef, save_keypoints
    from keyloc.mesh import load_mesh

    lm = load_mesh(mesh_path, units)
    kps = [Keypoint(f"kp{i:02d}", [float(c) for c in p], None, source) for i, p in enumerate(xyz)]
    return save_keypoints(KeypointSet(MeshRef(str(mesh_path), lm.sha256, lm.scale_to_m), kps), path)


def _train_tiny(dataset: Path, split: str, kp_path: Path, out: Path, steps: int, hw=(96, 128)) -> Path:
    """A 16-feature, depth-2 hourglass trained for a few steps on the dataset's frames (in-process trainer)."""
    import torch

    from keyloc.formats.bop_reader import Dataset
    from keyloc.keypoints import load_keypoints
    from nn_server.trainer import InputConfig, Sample, TrainConfig, Trainer

    torch.set_num_threads(1)
    ks = load_keypoints(kp_path)
    ds = Dataset(dataset, split)
    samples = [Sample(ds.load_rgb(f), f.instances[0].uv, f.instances[0].vis) for f in ds]
    tr = Trainer(
        {"name": "hourglass", "num_keypoints": len(ks.names), "features": 16, "depth": 2},
        InputConfig(height=hw[0], width=hw[1]),
        None,
        TrainConfig(batch_size=len(samples), lr=1e-3, augment=False, bf16="off", channels_last="off"),
        ks.sha256,
        ks.names,
    )
    for _ in range(steps):
        tr.train_on(samples)
    return tr.save(out)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from keyloc.control.generate import generate
    from keyloc.control.randomize import RandomizationConfig

    tmp = tmp_path_factory.mktemp("convert_e2e")
    mesh_path = tmp / "object.ply"
    mesh = _asymmetric_object()
    mesh.export(mesh_path)
    xyz, _ = trimesh.sample.sample_surface(mesh, 8, seed=1)
    kp = _keypoint_file(tmp / "kp.json", mesh_path, np.asarray(xyz), "m", "random")
    K = np.array(CAM["K"])
    cfg = RandomizationConfig(width=128, height=96, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
    generate(mesh_path, kp, 6, tmp / "ds", seed=0, config=cfg, units="m", split="test", progress=False)
    model = _train_tiny(tmp / "ds", "test", kp, tmp / "model.pt", steps=20)
    (tmp / "cam.json").write_text(json.dumps(CAM))
    return {"dir": tmp, "kp": kp, "model": model, "ds": tmp / "ds", "cam": tmp / "cam.json"}


def test_predict_json_writes_the_contract_result_and_an_overlay(tiny, scene_service, nn_service):
    tmp = tiny["dir"]
    image = sorted((tiny["ds"] / "test" / "000000" / "rgb").glob("*.png"))[0]
    out = _keyloc(
        "predict", "--model", str(tiny["model"]), "--image", str(image), "--camera", str(tiny["cam"]),
        "--keypoints", str(tiny["kp"]), "--out", str(tmp / "result.json"), "--overlay", str(tmp / "overlay.png"),
        "--min-score", "0", "--json", "--scene", scene_service, "--nn", nn_service,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout)
    assert result == json.loads((tmp / "result.json").read_text())
    assert len(result["keypoints"]) == 8
    for k in result["keypoints"]:
        assert {"name", "uv", "cov", "score", "visible_pred"} <= set(k)
        assert np.asarray(k["cov"]).shape == (2, 2)
    pose = result["pose"]
    assert pose["frame"] == "T_cam_model" and pose["method"] == "epnp_iterative" and pose["success"]
    assert np.asarray(pose["R"]).shape == (3, 3) and len(pose["t"]) == 3
    assert np.asarray(pose["cov6"]).shape == (6, 6) and isinstance(pose["reproj_err_px"], float)
    assert set(result["timing_ms"]) >= {"decode", "nn", "pnp", "total"}
    assert result["mc"] == 20  # no --mc: the NN service's default t, as it reports it
    assert result["timing_ms"]["total"] >= result["timing_ms"]["nn"] + result["timing_ms"]["pnp"]
    # the pose is the PnP of the returned keypoints: solve them here and compare
    uv = np.array([k["uv"] for k in result["keypoints"]])
    cov = np.array([k["cov"] for k in result["keypoints"]])
    from keyloc.keypoints import load_keypoints

    ref = solve_pnp(load_keypoints(tiny["kp"]).xyz, uv, np.array(CAM["K"]), cov=cov)
    np.testing.assert_allclose(pose["R"], ref.R, atol=1e-9)
    np.testing.assert_allclose(pose["t"], ref.t, atol=1e-9)
    np.testing.assert_allclose(pose["cov6"], ref.cov6, rtol=1e-6, atol=1e-15)
    ov = cv2.imread(str(tmp / "overlay.png"))
    assert ov is not None and ov.shape == (96, 128, 3)


def test_evaluate_writes_every_artefact_and_its_figures_match_the_library(tiny, scene_service, nn_service):
    rep = tiny["dir"] / "report"
    out = _keyloc(
        "evaluate", "--model", str(tiny["model"]), "--dataset", str(tiny["ds"]), "--keypoints", str(tiny["kp"]),
        "--out", str(rep), "--split", "test", "--min-score", "0", "--pnp", "epnp_iterative", "ransac+sqpnp",
        "--no-progress", "--scene", scene_service, "--nn", nn_service,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    for name in ("metrics.json", "estimates.csv", "report.md", "pck_at_c.png", "precision_at_s.png",
                 "add_accuracy.png", "contact_sheet.png"):  # fmt: skip
        assert (rep / name).stat().st_size > 0, name
    metrics = json.loads((rep / "metrics.json").read_text())
    assert len(metrics["runs"]) == 2 and metrics["n_targets"] == 6
    run = metrics["runs"]["model/epnp_iterative"]
    ests = read_bop_csv(rep / "estimates.csv")
    assert len(ests) == run["aggregate"]["n_success"] > 0
    # score the CSV's estimates here, with the scoring library, against the dataset's GT
    scene = load_bop_scene(tiny["ds"] / "test" / "000000", 128, 96)
    mesh = trimesh.load(str(tiny["ds"] / "models" / "obj_000001.ply"), process=False)
    pts = np.asarray(mesh.vertices) / 1000.0
    info = json.loads((tiny["ds"] / "models" / "models_info.json").read_text())["1"]
    model = Model(pts, info["diameter"] / 1000.0, identity_only(), np.asarray(mesh.faces))
    per = {(m["scene_id"], m["im_id"]): m for m in run["per_target"]}
    adds = []
    for e in ests:
        g = scene.gt[e.im_id][0]
        m = per[(e.scene_id, e.im_id)]
        adds.append(pe.add(e.R, e.t, g.R, g.t, pts))
        assert m["add_m"] == pytest.approx(adds[-1], rel=1e-9)
        assert m["re_deg"] == pytest.approx(pe.re(e.R, g.R), rel=1e-9, abs=1e-9)
        assert m["mssd_m"] == pytest.approx(pe.mssd(e.R, e.t, g.R, g.t, pts, identity_only()), rel=1e-9)
    assert run["aggregate"]["errors"]["add_m"]["mean"] == pytest.approx(np.mean(adds), rel=1e-9)
    targets = metrics["targets"]
    ar = average_recall(ests, targets, {0: scene}, {1: model})
    assert run["aggregate"]["bop19"]["ar_mssd"] == pytest.approx(ar["ar_mssd"], abs=1e-12)
    assert run["aggregate"]["bop19"]["ar_mspd"] == pytest.approx(ar["ar_mspd"], abs=1e-12)
    assert "ar_vsd" in run["aggregate"]["bop19"]  # the rendered dataset has depth
    report = (rep / "report.md").read_text()
    assert "model/epnp_iterative" in report and "model/ransac+sqpnp" in report


def test_predict_batch_over_a_bop_scene_uses_each_images_camera(tiny, scene_service, nn_service):
    scene = tiny["ds"] / "test" / "000000"
    out_dir = tiny["dir"] / "batch"
    out = _keyloc(
        "predict", "--model", str(tiny["model"]), "--image", str(scene), "--keypoints", str(tiny["kp"]),
        "--out", str(out_dir), "--min-score", "0", "--scene", scene_service, "--nn", nn_service,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    cams = json.loads((scene / "scene_camera.json").read_text())
    files = sorted(out_dir.glob("*.json"))
    assert [f.stem for f in files] == [f"{int(k):06d}" for k in sorted(cams, key=int)]
    for f in files:
        r = json.loads(f.read_text())
        np.testing.assert_array_equal(np.ravel(r["K"]), cams[str(int(f.stem))]["cam_K"])


# The photo is the lower-right 128x96 crop of a wide-angle sensor whose optical axis passes 60 px left of and 45 px
# above it, barrel distortion k1 = -0.04: every keypoint of the kite frame below moves 7-13 px under the lens.
KITE_CAM = {"K": [[140.0, 0.0, -60.0], [0.0, 140.0, -45.0], [0.0, 0.0, 1.0]], "width": 128, "height": 96,
            "dist": [-0.04, 0.0, 0.0, 0.0, 0.0]}  # fmt: skip
CV_CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def _lens(uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pinhole pixels -> where the lens puts them (OpenCV's model, applied here with cv2 directly)."""
    rays = np.linalg.solve(K, np.column_stack([uv, np.ones(len(uv))]).T).T
    return cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)


def _through_the_lens(image: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The photo the distorted camera takes of a pinhole image: each distorted pixel samples the pinhole image
    where cv2.undistortPoints puts it."""
    h, w = image.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([xx.ravel(), yy.ravel()], 1).reshape(-1, 1, 2)
    src = cv2.undistortPoints(pts, K, dist, R=None, P=K, criteria=CV_CRIT).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(image, src[..., 0], src[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def test_predict_with_a_distorted_camera_undistorts_the_photo_first(tmp_path, scene_service, nn_service):
    # A net that localises (the tiny net of the `tiny` fixture does not: a resampled photo moves its outputs by
    # tens of px), trained in a few seconds on procedural kite frames with coloured corner discs
    # (tests/_strong_kite.py); a held-out kite frame, photographed through the lens with cv2.
    from _strong_kite import train_kite_net
    from nn_synth import SHAPE, synth_frames

    from keyloc.keypoints import load_keypoints

    xyz = np.column_stack([SHAPE * 0.05, np.zeros(4)])  # the kite, flat, 10 cm across (m)
    trimesh.Trimesh(xyz, [[0, 1, 2], [0, 2, 3]]).export(tmp_path / "kite.ply")
    ks = load_keypoints(_keypoint_file(tmp_path / "kp.json", tmp_path / "kite.ply", xyz, "m", "manual"))
    tr = train_kite_net((96, 128), keypoints_sha256=ks.sha256, keypoint_names=ks.names)
    model = tr.save(tmp_path / "kite.ckpt")
    K, dist = np.array(KITE_CAM["K"]), np.array(KITE_CAM["dist"])
    frame = synth_frames(1, seed=11, hw=(96, 128))[0]
    photo = _through_the_lens(frame.image, K, dist)
    cv2.imwrite(str(tmp_path / "photo.png"), photo[:, :, ::-1])
    (tmp_path / "cam.json").write_text(json.dumps(KITE_CAM))
    out = _keyloc(
        "predict", "--model", str(model), "--image", str(tmp_path / "photo.png"), "--camera",
        str(tmp_path / "cam.json"), "--keypoints", str(tmp_path / "kp.json"), "--out", str(tmp_path / "r.json"),
        "--mc", "1", "--min-score", "0", "--json", "--scene", scene_service, "--nn", nn_service,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout)
    assert r["image_frame"] == "undistorted" and r["timing_ms"]["undistort"] > 0
    # The keypoints are where cv2.undistortPoints puts the lens image of the ground truth, to the net's accuracy
    # (measured 1.1 px at most), nowhere near where the lens put them (7-13 px away: a pipeline that skipped the
    # undistortion would report those, the net follows the discs).
    seen = _lens(frame.uv, K, dist)
    want = cv2.undistortPoints(seen.reshape(-1, 1, 2), K, dist, R=None, P=K, criteria=CV_CRIT).reshape(-1, 2)
    assert np.linalg.norm(seen - want, axis=1).min() > 7.0
    uv = np.array([k["uv"] for k in r["keypoints"]])
    assert np.linalg.norm(uv - want, axis=1).max() < 3.0, uv - want
    # PnP ran with the pinhole K on those undistorted keypoints
    ref = solve_pnp(ks.xyz, uv, K, cov=np.array([k["cov"] for k in r["keypoints"]]))
    np.testing.assert_allclose(r["pose"]["t"], ref.t, atol=1e-9)


def test_predict_with_a_prior_and_no_usable_keypoints_reports_no_pose(tiny, scene_service, nn_service):
    tmp = tiny["dir"]
    from keyloc.formats.bop_reader import Dataset

    ds = Dataset(tiny["ds"], "test")
    fr = ds.frame(*ds.frames()[2])
    (tmp / "prior.json").write_text(
        json.dumps({"type": "pose", "R": fr.instances[0].R.tolist(), "t": fr.instances[0].t.tolist()})
    )
    out = _keyloc(
        "predict", "--model", str(tiny["model"]), "--image", str(fr.rgb_path), "--camera", str(tiny["cam"]),
        "--keypoints", str(tiny["kp"]), "--out", str(tmp / "none.json"), "--prior", str(tmp / "prior.json"),
        "--min-score", "2", "--scene", scene_service, "--nn", nn_service,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr[-3000:]  # ran, but found no pose
    r = json.loads((tmp / "none.json").read_text())
    assert r["prior_used"] is True
    assert r["pose"]["success"] is False and r["pose"]["R"] is None
    assert "needs at least 4 keypoints, got 0" in r["pose"]["notes"][0]
    assert not any(k["used"] for k in r["keypoints"])


PVNET_C = np.array(
    [-0.0002315, 0.0020155, 0.0132825]
)  # PVNet cat frame -> BOP obj_000006 frame (PROVENANCE.md)
LINEMOD_K = [[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]]


def test_predict_on_the_real_linemod_cat_photo_writes_its_overlay(
    shared_data, tmp_path, scene_service, nn_service
):
    from keyloc.control.generate import generate
    from keyloc.control.randomize import RandomizationConfig

    demo = shared_data / "pvnet_cat_demo"
    mesh_path = shared_data / "lmo_bop_subset" / "models" / "obj_000006.ply"
    if not (demo / "cat.jpg").exists() or not mesh_path.exists():
        pytest.skip("pvnet_cat_demo or the LM-O cat model is absent")
    xyz = np.loadtxt(demo / "cat_points_3d.txt")[:8] - PVNET_C  # 8 FPS surface keypoints, BOP model frame (m)
    kp = _keypoint_file(tmp_path / "cat_kp.json", mesh_path, xyz, "mm", "imported")
    cfg = RandomizationConfig(width=160, height=120, fx=143.1, fy=143.4, cx=81.3, cy=60.5)
    generate(
        mesh_path, kp, 3, tmp_path / "cat_ds", seed=0, config=cfg, units="mm", split="test", progress=False
    )
    model = _train_tiny(tmp_path / "cat_ds", "test", kp, tmp_path / "cat.pt", steps=5, hw=(96, 128))
    (tmp_path / "cam.json").write_text(json.dumps({"K": LINEMOD_K, "width": 640, "height": 480}))
    out = _keyloc(
        "predict", "--model", str(model), "--image", str(demo / "cat.jpg"), "--camera", str(tmp_path / "cam.json"),
        "--keypoints", str(kp), "--out", str(tmp_path / "cat.json"), "--overlay", str(tmp_path / "cat_overlay.png"),
        "--min-score", "0", "--scene", scene_service, "--nn", nn_service,
    )  # fmt: skip
    assert out.returncode in (0, 2), out.stderr[-3000:]  # 2 = ran, no pose (a 5-step model need not find one)
    result = json.loads((tmp_path / "cat.json").read_text())
    assert len(result["keypoints"]) == 8 and result["image_size"] == [640, 480]
    ov = cv2.imread(str(tmp_path / "cat_overlay.png"))
    assert ov is not None and ov.shape == (480, 640, 3)
    photo = cv2.imread(str(demo / "cat.jpg"))
    assert (ov != photo).any()  # something was drawn
