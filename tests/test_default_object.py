"""The bundled default object: reproducible from its script, textured, asymmetric, sized as its LICENSE states."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from keyloc.assets import ASSETS_DIR, default_camera_path, default_object_path
from keyloc.camera import load_camera
from keyloc.mesh import load_mesh

REPO = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location(
        "make_default_object", REPO / "scripts/make_default_object.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def loaded():
    return load_mesh(default_object_path(), units="m")


def test_regenerates_byte_identically(tmp_path):
    written = _script().make(tmp_path)
    assert set(written) == {"obj", "mtl", "png", "license", "camera"}
    for path in written.values():
        committed = ASSETS_DIR / path.relative_to(tmp_path)
        assert committed.is_file(), f"{committed} is not committed"
        assert path.read_bytes() == committed.read_bytes(), f"{committed.name} differs from its regeneration"


def test_another_seed_changes_the_texture_only(tmp_path):
    a, b = _script().make(tmp_path / "a", seed=1), _script().make(tmp_path / "b", seed=2)
    assert a["obj"].read_bytes() == b["obj"].read_bytes()
    assert a["png"].read_bytes() != b["png"].read_bytes()


def test_files_are_small():
    total = sum(p.stat().st_size for p in (ASSETS_DIR / "default_object").iterdir())
    assert total < 300_000


def test_is_textured_with_distinct_face_colours(loaded):
    assert loaded.textured
    img = np.asarray(loaded.mesh.visual.material.image.convert("RGB"))
    mod = _script()
    # each face tile's base colour (its top-left inner pixel, inside the border) differs from every other's
    bases = []
    for k in range(len(mod.build_geometry()["tiles"])):
        y0, x0 = (k // mod.ATLAS_COLS) * mod.TILE, (k % mod.ATLAS_COLS) * mod.TILE
        bases.append(img[y0 + mod.MARGIN + 3, x0 + mod.MARGIN + 3].astype(int))
    bases = np.array(bases)
    d = np.abs(bases[:, None] - bases[None]).sum(-1)
    d[np.diag_indices(len(bases))] = 999
    assert d.min() >= 30, f"two face tiles have nearly the same colour (L1 distance {d.min()})"
    # every UV lies inside the texture
    uv = np.asarray(loaded.mesh.visual.uv)
    assert uv.min() >= 0 and uv.max() <= 1


def test_size_and_units_as_stated(loaded):
    size_mm = (loaded.bounds[1] - loaded.bounds[0]) * 1000
    text = (ASSETS_DIR / "default_object" / "LICENSE").read_text()
    stated = [float(x) for x in re.search(r"Size: ([\d.]+) x ([\d.]+) x ([\d.]+) mm", text).groups()]
    np.testing.assert_allclose(size_mm, stated, atol=0.05)
    assert 0.03 <= loaded.diameter <= 0.15  # a few centimetres to a decimetre
    assert "CC0" in text and "made by the keyloc project" in text
    # auto units choose metres for it too
    assert load_mesh(default_object_path()).units_chosen == "m"


def test_faces_point_outwards(loaded):
    # rays cast from just outside each face centre along its normal never re-enter the object through the
    # face itself; and the enclosed volume is positive (consistent outward winding)
    m = loaded.mesh
    assert trimesh.triangles.mass_properties(m.triangles).volume > 0
    centres = m.triangles_center + 1e-6 * m.face_normals
    hit = m.ray.intersects_any(centres, m.face_normals)
    # faces on the top of the block under the stub, and wall/step parts under the wedge, are covered; all others
    # must see free space along their normal
    assert hit.mean() < 0.1


def _surface_points(mesh: trimesh.Trimesh, n: int = 6000) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface_even(mesh, n, seed=0)
    return np.asarray(pts)


def test_no_rotation_maps_it_onto_itself(loaded):
    """Any proper symmetry fixes the surface's centroid and permutes its principal axes, so the candidate set
    is: rotations by 360/n (n = 2..12) about each principal axis and about each coordinate axis, plus the 24
    rotations of the cube about the principal frame. None may map the surface onto itself within 2 % of d."""
    pts = _surface_points(loaded.mesh)
    c = pts.mean(0)
    q = pts - c
    _, axes = np.linalg.eigh(q.T @ q)
    cands = []
    for ax in [*axes.T, *np.eye(3)]:
        for n in range(2, 13):
            for k in range(1, n):
                cands.append(Rotation.from_rotvec(ax * 2 * np.pi * k / n).as_matrix())
    for R in Rotation.create_group("O").as_matrix():
        cands.append(axes @ R @ axes.T)
    tree = cKDTree(q)
    d = loaded.diameter
    worst = np.inf
    for R in cands:
        if np.allclose(R, np.eye(3), atol=1e-9):
            continue
        dist, _ = tree.query(q @ R.T)
        worst = min(worst, float(dist.mean()))
    assert worst > 0.02 * d, f"a candidate rotation maps the object onto itself (mean distance {worst:.2e} m)"
    # the test can fail: the bounding box alone (a box is symmetric) is mapped onto itself by a 180-degree turn
    box = _surface_points(trimesh.creation.box(extents=loaded.bounds[1] - loaded.bounds[0]))
    box = box - box.mean(0)
    dist, _ = cKDTree(box).query(box @ Rotation.from_rotvec([np.pi, 0, 0]).as_matrix().T)
    assert dist.mean() < 0.02 * d


def test_default_camera_reads_as_a_realsense_class_camera():
    cam = load_camera(default_camera_path())
    assert (cam.width, cam.height) == (640, 480)
    assert 580 <= cam.K[0, 0] <= 650 and cam.K[0, 0] == cam.K[1, 1]
    assert (cam.K[0, 2], cam.K[1, 2]) == ((640 - 1) / 2, (480 - 1) / 2)
    assert not cam.has_distortion
