"""Seeders give N distinct, spaced, on-surface, reproducible keypoints; the keypoint-set file round-trips."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from generate_fixtures import textured_box

from keyloc.generate.seed import import_keypoints, read_kpts3d_json, seed_keypoints
from keyloc.keypoints import (
    KeypointFileError,
    canonical_sha256,
    from_json,
    load_keypoints,
    save_keypoints,
    surface_distance,
)
from keyloc.mesh import load_mesh
from keyloc.render.renderer import Renderer

N = 12
VIEWS = 6  # enough views for a box; keeps the detector seeders within the test budget


@pytest.fixture(scope="module")
def box_mesh(tmp_path_factory):
    p = tmp_path_factory.mktemp("mesh") / "box.obj"
    textured_box().export(p)
    return load_mesh(p)


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(480, 480)
    yield r
    r.close()


def min_pairwise(x):
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    d[np.diag_indices(len(x))] = np.inf
    return d.min()


@pytest.mark.parametrize("method", ["random", "fps", "orb", "sift", "surf"])
def test_seeder_gives_n_distinct_spaced_surface_points_reproducibly(box_mesh, renderer, method):
    spacing = 0.01
    ks = seed_keypoints(box_mesh, method, N, seed=3, views=VIEWS, min_spacing_m=spacing, renderer=renderer)
    x = ks.xyz
    assert x.shape == (N, 3) and len(set(ks.names)) == N
    assert surface_distance(box_mesh.mesh, x).max() < 1e-6 * box_mesh.diameter
    assert min_pairwise(x) >= spacing
    assert ks.seeder.method == method and ks.seeder.n == N and ks.seeder.min_spacing_m == spacing
    if method in ("orb", "sift"):
        assert {k.source for k in ks.keypoints} <= {method, "fps"}
        assert sum(k.source == method for k in ks.keypoints) >= N // 2  # the checker texture has corners
    if method == "surf":
        assert {k.source for k in ks.keypoints} <= {"surf", "doh", "fps"}
    again = seed_keypoints(box_mesh, method, N, seed=3, views=VIEWS, min_spacing_m=spacing, renderer=renderer)
    assert again.sha256 == ks.sha256


def test_different_seeds_give_different_random_points(box_mesh):
    a = seed_keypoints(box_mesh, "random", N, seed=0, views=VIEWS)
    b = seed_keypoints(box_mesh, "random", N, seed=1, views=VIEWS)
    assert a.sha256 != b.sha256


def test_fps_spreads_points_at_least_1_5x_farther_than_random(box_mesh):
    for seed in (0, 1, 2):
        r = seed_keypoints(box_mesh, "random", N, seed=seed, views=VIEWS)
        f = seed_keypoints(box_mesh, "fps", N, seed=seed, views=VIEWS)
        assert min_pairwise(f.xyz) >= 1.5 * min_pairwise(r.xyz)


def test_impossible_spacing_is_an_error(box_mesh):
    from keyloc.generate.seed import SeedError

    with pytest.raises(SeedError, match="spacing"):
        seed_keypoints(box_mesh, "random", N, seed=0, views=VIEWS, min_spacing_m=box_mesh.diameter)


def test_seed_normals_are_unit_face_normals(box_mesh):
    ks = seed_keypoints(box_mesh, "fps", N, seed=0, views=VIEWS)
    n = np.array([k.normal for k in ks.keypoints])
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    # on a box every normal is an axis direction
    assert np.all(np.isclose(np.abs(n).max(axis=1), 1.0))


# ------------------------------------------------------------------------------------------------ the file


def test_canonical_hash_is_the_documented_json():
    names = ["kp00", "kp01"]
    xyz = np.array([[0.1234567891234, -0.0, 1.0], [-2e-10, 0.5, 0.25]])
    text = '[["kp00",[0.123456789,0.0,1.0]],["kp01",[0.0,0.5,0.25]]]'
    assert canonical_sha256(names, xyz) == hashlib.sha256(text.encode()).hexdigest()


def test_file_round_trips_and_validates_against_its_mesh(box_mesh, tmp_path):
    ks = seed_keypoints(box_mesh, "random", N, seed=0, views=VIEWS)
    p = save_keypoints(ks, tmp_path / "kp.json")
    assert not (tmp_path / "kp.json.tmp").exists()
    d = json.loads(p.read_text())
    assert (
        d["format"] == "keyloc.keypoints" and d["version"] == 1 and d["units"] == "m" and d["frame"] == "mesh"
    )
    assert d["mesh"] == {"path": box_mesh.path, "sha256": box_mesh.sha256, "scale_to_m": 1.0}
    assert set(d["keypoints"][0]) == {"name", "xyz", "normal", "source", "link"}
    assert set(d["seeder"]) == {"method", "seed", "n", "views", "min_spacing_m"}
    back = load_keypoints(p, box_mesh)
    assert back.sha256 == ks.sha256 == d["sha256"]
    np.testing.assert_array_equal(back.xyz, ks.xyz)


def test_loading_rejects_a_tampered_or_mismatched_file(box_mesh, tmp_path):
    ks = seed_keypoints(box_mesh, "random", N, seed=0, views=VIEWS)
    d = ks.to_json()
    moved = json.loads(json.dumps(d))
    moved["keypoints"][0]["xyz"][0] += 0.01
    with pytest.raises(KeypointFileError, match="sha256"):
        from_json(moved)
    moved["sha256"] = canonical_sha256(
        [k["name"] for k in moved["keypoints"]], [k["xyz"] for k in moved["keypoints"]]
    )
    p = tmp_path / "off.json"
    p.write_text(json.dumps(moved))
    with pytest.raises(KeypointFileError, match="off the mesh surface"):
        load_keypoints(p, box_mesh)
    other = json.loads(json.dumps(d))
    other["mesh"]["sha256"] = "0" * 64
    p.write_text(json.dumps(other))
    with pytest.raises(KeypointFileError, match="mesh sha256 mismatch"):
        load_keypoints(p, box_mesh)


def test_imported_lmo_semantic_keypoints_lie_on_the_model(shared_data):
    root = shared_data / "lmo_bop_subset"
    lm = load_mesh(root / "models" / "obj_000001.ply")
    pts = read_kpts3d_json(root / "kpts3d_semantic_keypoints.json", "lmo", 1)
    ks = import_keypoints(lm, pts)
    assert len(ks.keypoints) == len(pts) and all(k.source == "imported" for k in ks.keypoints)
    # hand annotations sit on the surface to within a few mm; snapping puts them exactly on it
    assert np.linalg.norm(ks.xyz - pts, axis=1).max() < 0.005
    assert surface_distance(lm.mesh, ks.xyz).max() < 1e-9


def test_orb_on_the_textured_fuze_bottle(shared_data, renderer):
    lm = load_mesh(shared_data / "pyrender_models" / "fuze.obj")
    ks = seed_keypoints(lm, "orb", 8, seed=0, views=VIEWS, renderer=renderer)
    assert sum(k.source == "orb" for k in ks.keypoints) >= 4
    assert surface_distance(lm.mesh, ks.xyz).max() < 1e-6 * lm.diameter


def test_keyloc_seed_command_writes_a_valid_file(box_mesh, tmp_path, capsys):
    from clients.cli import main

    out = tmp_path / "kp.json"
    rc = main(
        ["seed", "--mesh", box_mesh.path, "--method", "fps", "-n", "6", "--views", "4", "--out", str(out)]
    )
    assert rc == 0
    assert f"wrote {out}" in capsys.readouterr().out
    ks = load_keypoints(out, box_mesh)
    assert len(ks.keypoints) == 6 and ks.seeder.method == "fps" and ks.seeder.views == 4


def test_keyloc_seed_refuses_to_replace_a_keypoint_set_without_overwrite(box_mesh, tmp_path, capsys):
    from clients.cli import main

    out = tmp_path / "kp.json"
    out.write_text("hand-clicked")
    argv = ["seed", "--mesh", box_mesh.path, "--method", "fps", "-n", "6", "--views", "4", "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"keyloc seed: --out {out} exists; pass --overwrite to replace it"
    assert out.read_text() == "hand-clicked"
    assert main([*argv, "--overwrite"]) == 0
    assert len(load_keypoints(out, box_mesh).keypoints) == 6


# ----------------------------------------------------------------------- an implausible size refuses to seed


@pytest.fixture(scope="module")
def millimetre_box(tmp_path_factory):
    """A 200 x 150 x 100 mm box written in millimetres (a PLY carries no units)."""
    import trimesh

    p = tmp_path_factory.mktemp("mm") / "box_mm.ply"
    trimesh.creation.box(extents=(200.0, 150.0, 100.0)).export(p)
    return p


def _seed(capsys, mesh, out, *extra: str) -> tuple[int, str]:
    from clients.cli import main

    rc = main(
        ["seed", "--mesh", str(mesh), "--method", "fps", "-n", "4", "--views", "2", "--out", str(out), *extra]
    )
    return rc, capsys.readouterr().err


def test_keyloc_seed_refuses_a_millimetre_mesh_read_as_metres(millimetre_box, tmp_path, capsys):
    out = tmp_path / "kp.json"
    rc, err = _seed(capsys, millimetre_box, out, "--units", "m")
    assert rc == 2 and not out.exists()
    diameter = float(np.sqrt(200.0**2 + 150.0**2 + 100.0**2))  # 269.26 m read as metres
    line = err.strip().splitlines()[-1]
    assert f"{diameter:.4g} m" in line and "1 mm - 20 m" in line and "--force" in line and "--units" in line


def test_keyloc_seed_refuses_a_metre_mesh_read_as_millimetres(box_mesh, tmp_path, capsys):
    rc, err = _seed(capsys, box_mesh.path, tmp_path / "kp.json", "--units", "mm")
    assert rc == 2 and "1 mm - 20 m" in err  # 0.27 mm


def test_keyloc_seed_force_accepts_the_implausible_size(millimetre_box, tmp_path, capsys):
    out = tmp_path / "kp.json"
    rc, err = _seed(capsys, millimetre_box, out, "--units", "m", "--force")
    assert rc == 0 and out.exists() and "implausible" in err  # still warned


def test_the_plausible_range_is_stated_once_in_mesh_py():
    from keyloc import mesh

    assert mesh.PLAUSIBLE_DIAMETER_M == (1e-3, 20.0)
    assert mesh.implausible_size(0.999e-3, "m") and mesh.implausible_size(20.001, "m")
    assert mesh.implausible_size(1e-3, "m") is None and mesh.implausible_size(20.0, "m") is None


# ------------------------------------------------------------- detector picks spread over the object (PnP)


def _span(xyz: np.ndarray) -> float:
    return float(np.linalg.norm(xyz[:, None] - xyz[None], axis=-1).max())


@pytest.fixture(scope="module")
def lmo_driller(shared_data):
    """LM-O's driller (obj_000008, vertex-coloured, 26 cm): the doh detector put every pick on its front end."""
    return load_mesh(shared_data / "lmo_bop_subset" / "models" / "obj_000008.ply")


@pytest.mark.parametrize("method", ["orb", "sift", "surf"])
def test_detector_picks_span_at_least_half_the_diameter_on_a_real_object(lmo_driller, renderer, method):
    ks = seed_keypoints(lmo_driller, method, 12, seed=0, views=24, renderer=renderer)
    assert all(k.source in (method, "doh") for k in ks.keypoints)  # detections, not the fps top-up
    assert _span(ks.xyz) >= 0.5 * lmo_driller.diameter, _span(ks.xyz) / lmo_driller.diameter


def test_keypoint_spread_reports_span_and_rms_radius():
    from keyloc.generate.seed import keypoint_spread

    xyz = np.array([[0.0, 0, 0], [0.3, 0, 0], [0.0, 0.4, 0], [0.3, 0.4, 0]])  # a 0.3 x 0.4 m rectangle
    s = keypoint_spread(xyz, diameter=1.0)
    assert s["span_m"] == pytest.approx(0.5) and s["span_fraction"] == pytest.approx(0.5)
    assert s["rms_radius_m"] == pytest.approx(0.25)  # every corner is 0.25 m from the centre


def test_keyloc_seed_prints_the_spread(box_mesh, tmp_path, capsys):
    from clients.cli import main

    rc = main(["seed", "--mesh", box_mesh.path, "--method", "fps", "-n", "6", "--views", "4",
               "--out", str(tmp_path / "kp.json")])  # fmt: skip
    out = capsys.readouterr().out
    ks = load_keypoints(tmp_path / "kp.json", box_mesh)
    pct = 100 * _span(ks.xyz) / box_mesh.diameter
    assert rc == 0 and f"span {_span(ks.xyz):.4g} m ({pct:.0f} % of the diameter)" in out


def test_the_seed_op_reports_the_spread(box_mesh, scene_service):
    from protocol.client import Client

    with Client(scene_service) as c:
        mesh_id = c.call("load_mesh", {"path": box_mesh.path})[0]["mesh_id"]
        r = c.call("seed", {"mesh_id": mesh_id, "method": "fps", "n": 5, "views": 4}, timeout_s=120)[0]
    xyz = np.array([k["xyz"] for k in r["keypoints"]["keypoints"]])
    assert r["spread"]["span_m"] == pytest.approx(_span(xyz))
    assert r["spread"]["span_fraction"] == pytest.approx(_span(xyz) / box_mesh.diameter)
