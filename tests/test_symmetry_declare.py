"""Symmetric objects (issue 23, item 3): declare, check and detect the symmetries of any mesh, BOP models_info as
one input, and keypoint labels taken under the canonical equivalent pose (keyloc/generate/symmetry.py,
`keyloc symmetry`, the view pool's `symmetries`)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import trimesh

from keyloc.generate import symmetry as S

# LM-O eggbox (obj 10) as models_info.json stores it: one 4x4 row-major matrix, translation in mm
EGGBOX = [-0.999964, -0.00333777, -0.0077452, 0.232611, 0.00321462, -0.999869, 0.0158593, 0.694388,
          -0.00779712, 0.0158338, 0.999844, -0.0792063, 0, 0, 0, 1]  # fmt: skip
BOX_EXTENTS = (0.08, 0.05, 0.03)  # three different sides: exactly the three half turns about x, y, z


def rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def diameter(mesh) -> float:
    v = np.asarray(mesh.vertices)
    return float(np.max(np.linalg.norm(v[:, None] - v[None], axis=2)))


@pytest.fixture(scope="module")
def box():
    return trimesh.creation.box(extents=BOX_EXTENTS)


@pytest.fixture(scope="module")
def cylinder():
    return trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64)


HALF_TURNS = [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]


# ------------------------------------------------------------------------------------------------ detection


def test_detect_finds_the_three_half_turns_of_a_box(box):
    det = S.detect_symmetries(box, diameter(box))
    sym = det.symmetries
    assert not sym.continuous, det.lines()
    assert len(sym.discrete) == 3, det.lines()
    for H in HALF_TURNS:  # each half turn exactly once, about an axis through the centre (t = 0)
        assert sum(np.array_equal(R, H) for R, _ in sym.discrete) == 1, det.lines()
    for _, t in sym.discrete:
        assert np.abs(t).max() < 1e-9


def test_detect_finds_the_axis_and_the_flip_of_a_cylinder(cylinder):
    det = S.detect_symmetries(cylinder, diameter(cylinder))
    sym = det.symmetries
    assert len(sym.continuous) == 1, det.lines()
    axis, offset = sym.continuous[0]
    assert abs(abs(float(axis[2])) - 1.0) < 1e-6 and np.abs(offset).max() < 1e-6
    assert len(sym.discrete) == 1, det.lines()  # one flip; the others are it composed with the axis
    R, t = sym.discrete[0]
    assert np.allclose(R @ [0, 0, 1], [0, 0, -1], atol=1e-9) and abs(np.trace(R) + 1) < 1e-9  # a half turn
    assert np.abs(t).max() < 1e-9


def test_detect_finds_nothing_on_an_asymmetric_mesh():
    # an L-shaped block with a notch: no rotation maps it onto itself
    a = trimesh.creation.box(extents=(0.08, 0.03, 0.02))
    b = trimesh.creation.box(extents=(0.02, 0.05, 0.02))
    b.apply_translation([0.03, 0.04, 0.0])
    c = trimesh.creation.box(extents=(0.01, 0.01, 0.03))
    c.apply_translation([-0.035, 0.0, 0.02])
    m = trimesh.util.concatenate([a, b, c])
    det = S.detect_symmetries(m, diameter(m))
    assert det.symmetries.empty, det.lines()


# ------------------------------------------------------------------------------------------------ checking


def _decl(*Rs, t=(0.0, 0.0, 0.0)):
    mats = []
    for R in Rs:
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, t
        mats.append(M.ravel().tolist())
    return {"units": "m", "symmetries_discrete": mats}


def test_check_accepts_a_true_declaration_and_rejects_a_false_one_with_its_distance(box):
    d = diameter(box)
    res = S.check_symmetries(box, S.parse_declaration(_decl(HALF_TURNS[2])), d)
    assert all(r.ok for r in res) and max(r.mean_m for r in res) < 1e-9  # a box's half turn is exact
    quarter = rz(math.pi / 2)  # the 0.08 x 0.05 footprint turned by 90 degrees sticks out
    with pytest.raises(S.SymmetryError) as e:
        S.check_symmetries(box, S.parse_declaration(_decl(quarter)), d)
    msg = str(e.value)
    assert "\n" not in msg and "does not map the mesh onto itself" in msg
    assert "symmetries_discrete[0]" in msg and "rotation by 90 deg about [0, 0, 1]" in msg
    mean_mm = float(re.search(r"mean ([0-9.]+) mm", msg).group(1))
    # independently: other samples, their distance to the box after the quarter turn (trimesh closest point)
    pts, _ = trimesh.sample.sample_surface(box, 4000, seed=11)
    _, dist, _ = trimesh.proximity.closest_point(box, pts @ quarter.T)
    assert mean_mm == pytest.approx(1e3 * dist.mean(), rel=0.1)
    assert mean_mm > 0.0125 * d * 1e3  # over the tolerance it was judged by


def test_a_continuous_axis_off_the_cylinder_axis_is_rejected(cylinder):
    bad = {"units": "m", "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0.01, 0, 0]}]}
    with pytest.raises(
        S.SymmetryError, match=r"symmetries_continuous\[0\].*does not map the mesh onto itself"
    ):
        S.check_symmetries(cylinder, S.parse_declaration(bad), diameter(cylinder))
    good = {"units": "m", "symmetries_continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 0.02]}]}
    assert all(r.ok for r in S.check_symmetries(cylinder, S.parse_declaration(good), diameter(cylinder)))


def test_malformed_declarations_stop_with_one_line():
    with pytest.raises(S.SymmetryError, match="mirror"):
        S.parse_declaration(_decl(np.diag([1.0, 1, -1])))
    with pytest.raises(S.SymmetryError, match="units must be 'm'"):
        S.parse_declaration({"units": "mm", "symmetries_discrete": []})
    with pytest.raises(S.SymmetryError, match=r"symmetries_discrete\[0\]: expected 16"):
        S.parse_declaration({"symmetries_discrete": [[1, 0, 0]]})


# ------------------------------------------------------------------------------------------------ BOP input


def test_bop_models_info_parses_into_bop_toolkits_transforms(tmp_path):
    from keyloc.convert.symmetry import symmetry_transformations

    info = {
        "10": {"diameter": 164.628, "symmetries_discrete": [EGGBOX]},
        "3": {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 10.0]}]},
        "1": {"diameter": 102.099},
    }
    (tmp_path / "models_info.json").write_text(json.dumps(info))
    sym = S.load_declaration(tmp_path / "models_info.json", obj_id=10)
    assert len(sym.discrete) == 1 and not sym.continuous
    R, t = sym.discrete[0]
    M = np.asarray(EGGBOX, np.float64).reshape(
        4, 4
    )  # bop_toolkit: row-major 4x4, R = M[:3, :3], t = M[:3, 3]
    assert np.abs(R - M[:3, :3]).max() < 1e-4  # the stored 6 digits, re-orthonormalised
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and np.linalg.det(R) > 0
    assert np.array_equal(t, np.array([0.232611, 0.694388, -0.0792063]) * 1e-3)  # mm -> m
    # the scoring set equals keyloc.convert.symmetry's (bop_toolkit's get_symmetry_transformations)
    Rs, ts = sym.scoring_transformations()
    Rb, tb = symmetry_transformations(info["10"], unit_to_m=1e-3)
    assert Rs.shape == Rb.shape == (2, 3, 3)
    assert np.abs(Rs - Rb).max() < 1e-4 and np.abs(ts - tb).max() < 1e-12
    # a continuous axis: unit axis, offset in metres, the same discretisation as bop_toolkit
    cont = S.load_declaration(tmp_path / "models_info.json", obj_id=3)
    (a, o), = cont.continuous  # fmt: skip
    assert np.array_equal(a, [0, 0, 1]) and np.allclose(o, [0, 0, 0.01], rtol=0, atol=1e-15)
    Rs, ts = cont.scoring_transformations()
    Rb, tb = symmetry_transformations(info["3"], unit_to_m=1e-3)
    assert Rs.shape == Rb.shape and np.abs(Rs - Rb).max() < 1e-12 and np.abs(ts - tb).max() < 1e-12
    assert S.load_declaration(tmp_path / "models_info.json", obj_id=1).empty
    with pytest.raises(S.SymmetryError, match="needs --obj-id"):
        S.load_declaration(tmp_path / "models_info.json")


def test_lmo_eggbox_and_glue_declarations_check_and_a_turned_one_does_not(shared_data):
    from keyloc.convert.symmetry import rotation_about_axis
    from keyloc.mesh import load_mesh

    root = shared_data / "lmo_bop_subset" / "models"
    for oid in (10, 11):  # eggbox, glue: one fitted half turn each (179.8 and 178.5 deg)
        lm = load_mesh(root / f"obj_{oid:06d}.ply")
        sym = S.load_declaration(root / "models_info.json", loaded=lm)  # obj id from the file name
        assert len(sym.discrete) == 1 and not sym.continuous  # glue's square (a 3 deg turn) closes onto I
        res = S.check_symmetries(lm.mesh, sym, lm.diameter)
        assert max(r.mean_m for r in res) < 0.01 * lm.diameter
        R, _ = sym.discrete[0]
        a, _ = S.axis_angle(R)
        Q = rotation_about_axis(math.radians(10), a) @ R  # 10 degrees more, about the centroid
        c = np.asarray(lm.mesh.centroid)
        wrong = S.Symmetries(discrete=[(Q, c - Q @ c)])
        with pytest.raises(S.SymmetryError, match="does not map the mesh onto itself"):
            S.check_symmetries(lm.mesh, wrong, lm.diameter)


def test_a_declared_generator_is_closed_into_its_group():
    sym = S.parse_declaration(
        _decl(rz(math.pi / 2))
    )  # a quarter turn: the group C4 has 3 non-identity elements
    assert len(sym.discrete) == 3
    angles = sorted(round(math.degrees(S.rotation_angle(R))) for R, _ in sym.discrete)
    assert angles == [90, 90, 180]


# ------------------------------------------------------------------------------------------------ canonical labels


def _project(xyz, K, R, t):
    X = xyz @ R.T + t
    uv = X @ K.T
    return uv[:, :2] / uv[:, 2:]


K = np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]])


def test_canonical_pose_of_a_box_is_the_group_member_closest_to_the_identity(box):
    sym = S.parse_declaration(_decl(*HALF_TURNS))
    R = rz(math.radians(170)) @ rx(0.2)
    t = np.array([0.01, -0.02, 0.4])
    Rc, tc = S.canonical_pose(R, t, sym)
    # by hand: R diag(-1, -1, 1) = rz(170 deg) rz(180 deg) rx(-0.2) = rz(-10 deg) rx(-0.2), the member nearest I
    assert np.allclose(Rc, rz(math.radians(-10)) @ rx(-0.2), atol=1e-12)
    members = [R, *(R @ H for H in HALF_TURNS)]
    assert np.array_equal(Rc, max(members, key=np.trace)) and np.array_equal(tc, t)  # t_s = 0: t unchanged
    # every equivalent pose gets the same labels, though the raw labels of 3 of the 4 differ
    kp = np.array([[0.04, 0.01, 0.015], [-0.02, 0.025, 0.0], [0.0, -0.025, -0.01]])
    uv0 = _project(kp, K, Rc, tc)
    differ = 0
    for M in members:
        R2, t2 = S.canonical_pose(M, t, sym)
        assert np.allclose(R2, Rc, atol=1e-12) and np.allclose(t2, tc, atol=1e-12)
        assert np.allclose(_project(kp, K, R2, t2), uv0, atol=1e-9)
        differ += not np.allclose(_project(kp, K, M, t), uv0, atol=1e-3)
    assert differ == 3


def test_canonical_pose_with_a_continuous_axis_through_an_offset():
    o = np.array([0.01, 0.02, 0.0])
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64)
    cyl.apply_translation(o)
    sym = S.parse_declaration(
        {"units": "m", "symmetries_continuous": [{"axis": [0, 0, 1], "offset": o.tolist()}],
         "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 2 * o[1], 0, 0, -1, 0, 0, 0, 0, 1]]}  # flip about x through o
    )  # fmt: skip
    assert all(r.ok for r in S.check_symmetries(cyl, sym, diameter(cyl)))
    R = rx(0.3) @ rz(1.2)
    t = np.array([0.0, 0.01, 0.5])
    Rc, tc = S.canonical_pose(R, t, sym)
    # by hand: R rz(-1.2) = rx(0.3) is the closest to the identity (the flips are >= pi - 0.3 away), and a turn
    # by -1.2 about the axis through o moves the origin by o - rz(-1.2) o
    assert np.allclose(Rc, rx(0.3), atol=1e-12)
    assert np.allclose(tc, R @ (o - rz(-1.2) @ o) + t, atol=1e-12)
    kp = np.array([[0.04, 0.02, 0.05], [0.01, -0.01, -0.05], [-0.02, 0.02, 0.01]])  # on the surface
    uv0 = _project(kp, K, Rc, tc)
    for ang in (0.4, 2.0, -2.9):  # other members of the set: a turn about the axis, with and without the flip
        for flip in (False, True):
            Rs = rz(ang) @ (np.diag([1.0, -1, -1]) if flip else np.eye(3))
            ts = (rz(ang) @ (np.array([0, 2 * o[1], 0]) if flip else np.zeros(3))) + o - rz(ang) @ o
            R2, t2 = S.canonical_pose(R @ Rs, R @ ts + t, sym)
            assert np.allclose(R2, Rc, atol=1e-9) and np.allclose(t2, tc, atol=1e-9)
            assert np.allclose(_project(kp, K, R2, t2), uv0, atol=1e-6)
    # the canonical pose shows the same surface: the posed surface points lie on the original posed cylinder
    pts = np.asarray(cyl.vertices)
    moved = ((pts @ Rc.T + tc) - t) @ R  # back into the model frame of the given pose
    _, dist, _ = trimesh.proximity.closest_point(cyl, moved)
    assert dist.max() < 1.01 * 0.03 * (
        1 - math.cos(math.pi / 64)
    )  # within the 64-gon's sagitta of the circle


def test_an_asymmetric_object_keeps_its_labels():
    R, t = rz(2.5) @ rx(-1.0), np.array([0.02, 0.0, 0.3])
    assert S.as_symmetries(None) is None and S.as_symmetries({"symmetries_discrete": []}) is None
    Rc, tc = S.canonical_pose(R, t, S.Symmetries())
    assert np.array_equal(Rc, R) and np.array_equal(tc, t)


# ------------------------------------------------------------------------------------------------ the view pool


@pytest.fixture(scope="module")
def pool_setup(box):
    from keyloc.control.randomize import RandomizationConfig, for_mesh

    cfg = for_mesh(
        RandomizationConfig(width=320, height=240, fx=300.0, fy=300.0, cx=159.5, cy=119.5,
                            distance_range_m=(0.3, 0.4), rotation_mode="so3", max_truncation=0.0),
        box,
    )  # fmt: skip
    kp = np.array([[0.04, 0.01, 0.015], [-0.02, 0.025, 0.0], [0.0, -0.025, -0.01], [0.03, 0.0, -0.015]])
    return cfg, kp


@pytest.fixture(scope="module")
def renderer():
    from keyloc.render.renderer import Renderer

    r = Renderer(128, 128)
    yield r
    r.close()


def test_pool_views_are_unchanged_without_a_declaration(box, pool_setup, renderer):
    from keyloc.control.pool import PoolSpec, ViewRenderer, hull_vertices, render_view

    cfg, kp = pool_setup
    hull = hull_vertices(box)
    assert ViewRenderer.__init__.__defaults__ == (None,)  # no symmetries unless declared
    for i in range(3):
        a = render_view(renderer, cfg, 5, i, box, hull, kp)
        for sym in (None, S.as_symmetries({"symmetries_discrete": []})):
            v = render_view(renderer, cfg, 5, i, box, hull, kp, sym)
            assert json.dumps(v.record(), sort_keys=True) == json.dumps(a.record(), sort_keys=True)
            assert v.rgba.tobytes() == a.rgba.tobytes()
    ident = PoolSpec("m", "m", "k", {"width": 1}, 0).identity()
    assert sorted(ident) == ["keypoints_sha256", "mesh_sha256", "randomization", "seed", "units", "window"]
    assert PoolSpec("m", "m", "k", {"width": 1}, 0, symmetries={"x": 1}).identity()["symmetries"] == {"x": 1}


def test_pool_views_of_a_symmetric_object_carry_canonical_labels(box, pool_setup, renderer):
    from keyloc.control.pool import hull_vertices, render_view

    cfg, kp = pool_setup
    hull = hull_vertices(box)
    sym = S.parse_declaration(_decl(*HALF_TURNS))
    relabelled = 0
    for i in range(6):
        a = render_view(renderer, cfg, 5, i, box, hull, kp)
        b = render_view(renderer, cfg, 5, i, box, hull, kp, sym)
        assert b.rgba.tobytes() == a.rgba.tobytes() and b.origin == a.origin  # the same image
        assert np.array_equal(b.box, a.box)
        # independently: the member of {R, R H} with the largest trace, and the keypoints projected with it
        expect = max([a.R, *(a.R @ H for H in HALF_TURNS)], key=np.trace)
        assert np.allclose(b.R, expect, atol=1e-12) and np.allclose(b.t, a.t, atol=1e-12)
        assert np.allclose(b.uv, _project(kp, a.K, expect, a.t), atol=1e-6)
        relabelled += not np.allclose(b.uv, a.uv, atol=1e-3)
    assert relabelled >= 3  # so3 rotations: most views are relabelled (3 of 4 members are not the identity)


# ------------------------------------------------------------------------------------------------ the CLI


def test_cli_detect_accept_then_check(tmp_path, box, capsys):
    from clients.cli import main

    mesh = tmp_path / "part.ply"
    box.export(mesh)
    assert main(["symmetry", "detect", str(mesh), "--units", "m", "--accept"]) == 0
    out = capsys.readouterr()
    side = tmp_path / "part.symmetries.json"
    assert json.loads(out.out) == json.loads(side.read_text())  # stdout is the declaration that was written
    assert "ACCEPT" in out.err
    from keyloc.mesh import load_mesh

    lm = load_mesh(mesh, "m")
    found = S.find_declaration(lm)
    assert found is not None and len(found.discrete) == 3
    assert (
        main(["symmetry", "detect", str(mesh), "--units", "m", "--accept"]) == 2
    )  # never overwritten silently
    assert "--overwrite" in capsys.readouterr().err
    assert main(["symmetry", "check", str(mesh), str(side), "--units", "m"]) == 0
    assert "map" in capsys.readouterr().out
    # a false declaration: exit code 2 and one error line naming the transform and the surface distance
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "keyloc.symmetries", "version": 1, **_decl(rz(math.pi / 2))}))
    assert main(["symmetry", "check", str(mesh), str(bad), "--units", "m"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert len(err) == 1 and re.search(r"symmetries_discrete\[0\].*does not map.*mean [0-9.]+ mm", err[0])
    # a sidecar written for another mesh file is refused
    other = tmp_path / "other.ply"
    trimesh.creation.box(extents=(0.07, 0.05, 0.03)).export(other)
    assert main(["symmetry", "check", str(other), str(side), "--units", "m"]) == 2
    assert "another mesh file" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ over the socket


def test_render_pool_over_the_socket_follows_the_sidecar_and_names_a_bad_declaration(
    tmp_path, box, scene_service
):
    from keyloc.control.randomize import RandomizationConfig
    from protocol.client import Client, RemoteError

    mesh = tmp_path / "part.ply"
    box.export(mesh)
    cfg = RandomizationConfig(
        width=320,
        height=240,
        fx=300.0,
        fy=300.0,
        cx=159.5,
        cy=119.5,
        distance_range_m=(0.3, 0.4),
        rotation_mode="so3",
    ).to_json()
    with Client(scene_service, timeout_s=120) as c:
        mid = c.call("load_mesh", {"path": str(mesh), "units": "m"})[0]["mesh_id"]
        ks = c.call("seed", {"mesh_id": mid, "method": "random", "n": 4, "seed": 1})[0]["keypoints"]
        args = {"mesh_id": mid, "keypoints": ks, "config": cfg, "seed": 3, "start": 0, "stop": 4}
        plain = c.call("render_pool", args)[0]["views"]
        (tmp_path / "part.symmetries.json").write_text(json.dumps(_decl(*HALF_TURNS)))
        c.call("load_mesh", {"path": str(mesh), "units": "m"})
        declared = c.call("render_pool", args)[0]["views"]
        explicit_none = c.call("render_pool", {**args, "symmetries": None})[0]["views"]
        with pytest.raises(RemoteError) as e:
            c.call("render_pool", {**args, "symmetries": {"units": "m", "symmetries_discrete": [[1, 2, 3]]}})
        assert e.value.field == "symmetries"
        assert c.call("ping", {})[0]  # the service keeps serving
    assert explicit_none == plain
    for a, b in zip(plain, declared):
        # independently: the member of {R, R H} with the largest trace
        R = np.asarray(a["R"], np.float64)
        expect = max([R, *(R @ H for H in HALF_TURNS)], key=np.trace)
        assert np.allclose(b["R"], expect, atol=1e-9)
    assert sum(not np.allclose(a["uv"], b["uv"], atol=1e-3) for a, b in zip(plain, declared)) >= 2
