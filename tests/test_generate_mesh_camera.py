"""Mesh loading (units, diameter, errors, symmetry warning), camera files, projection and undistortion."""

from __future__ import annotations

import json
from itertools import combinations

import cv2
import numpy as np
import pytest
import trimesh
from generate_fixtures import K_ASYM, textured_box

from keyloc.camera import (
    Camera,
    CameraFileError,
    distort_points,
    load_camera,
    project,
    undistort_image,
    undistort_points,
)
from keyloc.mesh import MeshLoadError, exact_diameter, load_mesh

# ------------------------------------------------------------------------------------------------ projection

POINTS_CAM = np.array(
    [[0.0, 0.0, 1.0], [0.1, -0.05, 0.8], [-0.2, 0.15, 1.5], [0.03, 0.07, 0.4], [-0.11, -0.09, 2.2]]
)


def test_projection_matches_hand_computed_K_X_over_z():
    fx, fy, cx, cy = 600.0, 580.0, 300.25, 251.75
    expected = np.array([[fx * x / z + cx, fy * y / z + cy] for x, y, z in POINTS_CAM])
    uv, z = project(POINTS_CAM, K_ASYM)
    np.testing.assert_allclose(uv, expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(z, POINTS_CAM[:, 2])
    assert uv[0].tolist() == [cx, cy]  # the optical axis hits the principal point, a pixel-centre coordinate


def test_projection_with_pose_matches_cv2_projectPoints():
    rvec = np.array([0.3, -0.2, 0.1])
    R, _ = cv2.Rodrigues(rvec)
    t = np.array([0.05, -0.02, 0.9])
    pts = POINTS_CAM - [0, 0, 0.5]
    uv, _ = project(pts, K_ASYM, R, t)
    ref, _ = cv2.projectPoints(pts, rvec, t, K_ASYM, None)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), rtol=0, atol=1e-9)


def test_points_behind_the_camera_project_to_nan():
    uv, z = project(np.array([[0.0, 0.0, -1.0]]), K_ASYM)
    assert np.isnan(uv).all() and z[0] == -1.0


# ------------------------------------------------------------------------------------------------ distortion

CAM_DIST = Camera(K=K_ASYM, width=640, height=480, dist=[-0.28, 0.09, 0.001, -0.0005, -0.01])


def test_undistort_points_inverts_the_lens_model():
    """Distorted observations of known 3D points map back onto their pinhole-K projections."""
    rvec, t = np.zeros(3), np.zeros(3)
    pts = np.array([[x, y, 1.0] for x in np.linspace(-0.4, 0.4, 7) for y in np.linspace(-0.3, 0.3, 5)])
    observed, _ = cv2.projectPoints(pts, rvec, t, CAM_DIST.K, CAM_DIST.dist)
    pinhole, _ = project(pts, CAM_DIST.K)
    np.testing.assert_allclose(undistort_points(observed.reshape(-1, 2), CAM_DIST), pinhole, atol=1e-6)
    np.testing.assert_allclose(distort_points(pinhole, CAM_DIST), observed.reshape(-1, 2), atol=1e-9)


def test_undistort_image_moves_a_distorted_dot_to_its_pinhole_pixel():
    u_pin, v_pin = 520.0, 400.0
    u_d, v_d = distort_points(np.array([[u_pin, v_pin]]), CAM_DIST)[0]
    img = np.zeros((480, 640, 3), np.uint8)
    cv2.circle(img, (round(u_d), round(v_d)), 3, (255, 255, 255), -1)
    und = undistort_image(img, CAM_DIST)
    ys, xs = np.nonzero(und[..., 0] > 128)
    assert abs(xs.mean() - u_pin) < 1.0 and abs(ys.mean() - v_pin) < 1.0


# ------------------------------------------------------------------------------------------------ camera files


def test_reads_keyloc_json(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps(CAM_DIST.to_json()))
    cam = load_camera(p)
    np.testing.assert_array_equal(cam.K, K_ASYM)
    assert (cam.width, cam.height) == (640, 480) and cam.has_distortion


def test_reads_bop_scene_camera_entry(tmp_path):
    p = tmp_path / "scene_camera.json"
    p.write_text(json.dumps({"3": {"cam_K": K_ASYM.reshape(-1).tolist(), "depth_scale": 0.1}}))
    cam = load_camera(p, entry=3, width=640, height=480)
    np.testing.assert_array_equal(cam.K, K_ASYM)
    assert not cam.has_distortion
    with pytest.raises(CameraFileError, match="width and height"):
        load_camera(p, entry=3)


def test_reads_ros_camera_info_yaml(tmp_path):
    p = tmp_path / "ost.yaml"
    p.write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: c\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {K_ASYM.reshape(-1).tolist()}\n"
        "distortion_model: plumb_bob\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: {CAM_DIST.dist.tolist()}\n"
    )
    cam = load_camera(p)
    np.testing.assert_array_equal(cam.K, K_ASYM)
    np.testing.assert_array_equal(cam.dist, CAM_DIST.dist)


def test_reads_opencv_filestorage(tmp_path):
    p = tmp_path / "calib.yml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", K_ASYM)
    fs.write("distortion_coefficients", CAM_DIST.dist.reshape(1, -1))
    fs.release()
    cam = load_camera(p)
    np.testing.assert_array_equal(cam.K, K_ASYM)
    np.testing.assert_array_equal(cam.dist, CAM_DIST.dist)
    assert (cam.width, cam.height) == (640, 480)


def test_bad_K_is_rejected(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps({"K": [[-1, 0, 1], [0, 1, 1], [0, 0, 1]], "width": 4, "height": 4}))
    with pytest.raises(CameraFileError, match="positive"):
        load_camera(p)


# ------------------------------------------------------------------------------------------------ meshes


def test_diameter_is_the_exact_max_vertex_distance():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(300, 3)) * [1.0, 0.3, 0.2]
    brute = max(np.linalg.norm(a - b) for a, b in combinations(v, 2))
    assert exact_diameter(v) == pytest.approx(brute, rel=1e-12)
    flat = np.column_stack([rng.uniform(size=(50, 2)), np.zeros(50)])  # degenerate hull
    assert exact_diameter(flat) == pytest.approx(max(np.linalg.norm(a - b) for a, b in combinations(flat, 2)))


def test_unitless_millimetre_mesh_is_scaled_with_a_warning(tmp_path):
    box = trimesh.creation.box(extents=(100.0, 60.0, 40.0))
    p = tmp_path / "part.stl"
    box.export(p)
    lm = load_mesh(p)
    assert lm.units_chosen == "mm" and lm.scale_to_m == 0.001
    assert lm.diameter == pytest.approx(np.sqrt(0.1**2 + 0.06**2 + 0.04**2), rel=1e-9)
    assert lm.n_faces == 12
    np.testing.assert_allclose(lm.bounds, [[-0.05, -0.03, -0.02], [0.05, 0.03, 0.02]], atol=1e-12)
    assert any("no units" in w and "mm" in w for w in lm.warnings)
    assert load_mesh(p, units="m").scale_to_m == 1.0


def test_textured_obj_keeps_its_texture_and_frame(tmp_path):
    mesh = textured_box()
    mesh.apply_translation([0.3, 0.0, 0.0])  # off-centre: must not be re-centred
    p = tmp_path / "box.obj"
    mesh.export(p)
    lm = load_mesh(p)
    assert lm.units_chosen == "m" and lm.textured
    assert lm.bounds[0][0] == pytest.approx(0.2, abs=1e-6)
    assert len(lm.sha256) == 64


def test_bad_files_get_clear_errors(tmp_path):
    with pytest.raises(MeshLoadError, match="no such file"):
        load_mesh(tmp_path / "missing.ply")
    bad = tmp_path / "junk.ply"
    bad.write_bytes(b"not a ply at all\x00\x01")
    with pytest.raises(MeshLoadError, match="junk.ply"):
        load_mesh(bad)
    txt = tmp_path / "mesh.txt"
    txt.write_text("x")
    with pytest.raises(MeshLoadError, match="unsupported"):
        load_mesh(txt)


def test_pyrender_models_load_in_metres(shared_data):
    d = shared_data / "pyrender_models"
    fuze = load_mesh(d / "fuze.obj")
    assert fuze.units_chosen == "m" and fuze.textured and 0.1 < fuze.diameter < 0.5
    duck = load_mesh(d / "Duck.glb")
    assert duck.units_chosen == "m" and duck.textured and not any("no units" in w for w in duck.warnings)


def test_lmo_models_load_in_millimetres_with_the_models_info_diameter(shared_data):
    models = shared_data / "lmo_bop_subset" / "models"
    info = json.loads((models / "models_info.json").read_text())
    for obj_id in (1, 10):
        lm = load_mesh(models / f"obj_{obj_id:06d}.ply")
        assert lm.units_chosen == "mm" and lm.vertex_colored
        assert lm.diameter * 1000 == pytest.approx(info[str(obj_id)]["diameter"], abs=0.01)
        sym = [w for w in lm.warnings if "symmetr" in w]
        assert bool(sym) == (obj_id == 10)  # eggbox declares a discrete symmetry


def test_bop_style_ply_with_a_texture_file_loads_textured(tmp_path):
    """BOP textured models: `comment TextureFile`, per-vertex texture_u/texture_v, millimetres."""
    from PIL import Image

    Image.fromarray(np.full((8, 8, 3), (200, 30, 30), np.uint8)).save(tmp_path / "tex.png")
    (tmp_path / "obj_000001.ply").write_text(
        "ply\nformat ascii 1.0\ncomment TextureFile tex.png\nelement vertex 3\n"
        "property float x\nproperty float y\nproperty float z\nproperty float texture_u\nproperty float texture_v\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0 0 0\n50 0 0 1 0\n0 50 0 0 1\n3 0 1 2\n"
    )
    lm = load_mesh(tmp_path / "obj_000001.ply")
    assert lm.textured and lm.units_chosen == "mm"
    np.testing.assert_allclose(lm.mesh.vertices[1], [0.05, 0.0, 0.0])
