"""Pose metrics on hand-made cases whose answers are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import trimesh

from keyloc.convert.symmetry import identity_only, rotation_about_axis, symmetry_transformations
from keyloc.formats import bop_csv
from keyloc.score import pose_error as pe

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
W, H = 640, 480


def rot(deg, axis):
    return rotation_about_axis(math.radians(deg), np.asarray(axis, float))


def sym_4x4_mm(R, t_mm):
    m = np.eye(4)
    m[:3, :3] = R
    m[:3, 3] = t_mm
    return m.reshape(-1).tolist()


@pytest.fixture(scope="module")
def box():
    return trimesh.creation.box(extents=(0.1, 0.06, 0.04))


@pytest.fixture(scope="module")
def torus():
    return trimesh.creation.torus(major_radius=0.05, minor_radius=0.015)


R_G = rot(40.0, [0.3, -1.0, 0.5])
T_G = np.array([0.02, -0.01, 0.6])


def test_identity_pose_gives_zero_everywhere(box, torus):
    pts = np.asarray(torus.vertices)
    syms = identity_only()
    assert pe.add(R_G, T_G, R_G, T_G, pts) == 0.0
    assert pe.adi(R_G, T_G, R_G, T_G, pts) == 0.0
    assert pe.re(R_G, R_G) == pytest.approx(0.0, abs=1e-6)
    assert pe.te(T_G, T_G) == 0.0
    assert pe.proj(R_G, T_G, R_G, T_G, K, pts) == 0.0
    # the symmetry path composes R_g·R_s: rounding leaves ~1e-16 m / 1e-13 px
    assert pe.mssd(R_G, T_G, R_G, T_G, pts, syms) == pytest.approx(0.0, abs=1e-15)
    assert pe.mspd(R_G, T_G, R_G, T_G, K, pts, syms) == pytest.approx(0.0, abs=1e-12)
    assert pe.acpd(R_G, T_G, R_G, T_G, pts, syms) == pytest.approx(0.0, abs=1e-15)
    assert pe.mcpd(R_G, T_G, R_G, T_G, pts, syms) == pytest.approx(0.0, abs=1e-15)
    assert pe.iou_silhouette(R_G, T_G, R_G, T_G, K, pts, torus.faces) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("angle_deg", [0.01, 5.0, 37.0, 90.0, 179.0, 180.0])
def test_known_rotation_gives_its_angle(angle_deg):
    R_e = rot(angle_deg, [1.0, 2.0, -0.5]) @ R_G
    assert pe.re(R_e, R_G) == pytest.approx(angle_deg, abs=1e-6)
    # arccos is steep at ±1: at 180° one ulp of the trace is ~1.5e-8 rad
    assert pe.re_rad(R_e, R_G) == pytest.approx(math.radians(angle_deg), abs=1e-7)


def test_pure_translation_gives_its_norm_in_add_te_and_mssd(torus):
    pts = np.asarray(torus.vertices)
    dt = np.array([0.003, -0.004, 0.012])  # norm 0.013
    assert pe.add(R_G, T_G + dt, R_G, T_G, pts) == pytest.approx(0.013, rel=1e-12)
    assert pe.te(T_G + dt, T_G) == pytest.approx(0.013, rel=1e-12)
    assert pe.mssd(R_G, T_G + dt, R_G, T_G, pts, identity_only()) == pytest.approx(0.013, rel=1e-12)


def test_proj_of_a_fronto_parallel_shift_is_f_dx_over_z():
    # points in the plane z = 0 of the model, posed at depth 0.5 facing the camera: a shift dx moves each by f dx / z
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (50, 3)) * [1, 1, 0]
    t_g = np.array([0.0, 0.0, 0.5])
    assert pe.proj(np.eye(3), t_g + [0.01, 0, 0], np.eye(3), t_g, K, pts) == pytest.approx(600 * 0.01 / 0.5)


def test_adi_and_mssd_of_a_box_under_its_discrete_symmetry_are_zero(box):
    pts = np.asarray(box.vertices)
    R_s = rot(180.0, [0, 0, 1])
    info = {"symmetries_discrete": [sym_4x4_mm(R_s, [0.0, 0.0, 0.0])]}
    syms = symmetry_transformations(info)
    R_e = R_G @ R_s
    assert pe.adi(R_e, T_G, R_G, T_G, pts) == pytest.approx(0.0, abs=1e-12)
    assert pe.mssd(R_e, T_G, R_G, T_G, pts, syms) == pytest.approx(0.0, abs=1e-12)
    assert pe.mspd(R_e, T_G, R_G, T_G, K, pts, syms) == pytest.approx(0.0, abs=1e-9)
    # without the symmetry the same estimate is far off (half the box diagonal in the xy plane, twice)
    assert pe.mssd(R_e, T_G, R_G, T_G, pts, identity_only()) == pytest.approx(math.hypot(0.1, 0.06), rel=1e-9)
    assert pe.add(R_e, T_G, R_G, T_G, pts) > 0.05


def test_continuous_symmetry_about_an_offset_axis_in_mm():
    # a 64-sided cylinder whose axis runs along z through (10 mm, -5 mm, 0)
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.08, sections=64)
    offset_m = np.array([0.010, -0.005, 0.0])
    pts = np.asarray(cyl.vertices) + offset_m
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": (offset_m * 1000).tolist()}]}
    syms = symmetry_transformations(info, max_sym_disc_step=0.01)
    assert len(syms[0]) == math.ceil(math.pi / 0.01) == 315
    # rotate the estimate about that axis by 5 of the 64 sections: vertices land on vertices
    R_s = rot(360.0 * 5 / 64, [0, 0, 1])
    t_s = offset_m - R_s @ offset_m
    R_e, t_e = R_G @ R_s, R_G @ t_s + T_G
    diameter = pe.model_diameter(pts)
    assert pe.adi(R_e, t_e, R_G, T_G, pts) == pytest.approx(0.0, abs=1e-9)
    # the discretisation leaves at most half a step (π/315 rad) at radius 0.03 m
    assert pe.mssd(R_e, t_e, R_G, T_G, pts, syms) <= 0.03 * math.pi / 315 + 1e-12
    assert pe.mssd(R_e, t_e, R_G, T_G, pts, identity_only()) > 0.01 * diameter * 10


def test_discrete_times_continuous_symmetries_combine_like_bop_toolkit():
    info = {
        "symmetries_discrete": [sym_4x4_mm(rot(180.0, [1, 0, 0]), [0.0, 0.0, 0.0])],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    }
    Rs, ts = symmetry_transformations(info)
    assert Rs.shape == (630, 3, 3) and ts.shape == (630, 3)
    np.testing.assert_allclose(Rs[0], np.eye(3), atol=1e-15)  # identity first
    np.testing.assert_allclose(Rs[315], rot(180.0, [1, 0, 0]), atol=1e-15)  # (R_c0 = I) · R_d


def test_symmetry_translation_comes_out_in_metres():
    info = {"symmetries_discrete": [sym_4x4_mm(rot(180.0, [0, 0, 1]), [0.232611, 0.694388, -0.0792063])]}
    _, ts = symmetry_transformations(info)
    np.testing.assert_allclose(ts[1], [0.000232611, 0.000694388, -0.0000792063], rtol=1e-12)


def test_acpd_equals_add_without_symmetries_and_mcpd_equals_mssd(box):
    pts = np.asarray(box.vertices)
    R_e, t_e = rot(12.0, [0, 1, 1]) @ R_G, T_G + [0.004, 0.0, -0.01]
    assert pe.acpd(R_e, t_e, R_G, T_G, pts, identity_only()) == pytest.approx(
        pe.add(R_e, t_e, R_G, T_G, pts), rel=1e-12
    )
    syms = symmetry_transformations({"symmetries_discrete": [sym_4x4_mm(rot(180.0, [0, 0, 1]), [0, 0, 0])]})
    R_e2 = R_G @ rot(175.0, [0, 0, 1])
    assert pe.mcpd(R_e2, t_e, R_G, T_G, pts, syms) == pe.mssd(R_e2, t_e, R_G, T_G, pts, syms)
    # and with the symmetry ACPD picks the near symmetric pose: smaller than ADD
    assert pe.acpd(R_e2, t_e, R_G, T_G, pts, syms) < 0.5 * pe.add(R_e2, t_e, R_G, T_G, pts)


def test_ad_is_adi_for_symmetric_objects_and_bop_correct_thresholds_a_tenth_of_the_diameter(box):
    pts = np.asarray(box.vertices)
    R_e = R_G @ rot(180.0, [0, 0, 1])
    assert pe.ad(R_e, T_G, R_G, T_G, pts, symmetric=True) == pe.adi(R_e, T_G, R_G, T_G, pts)
    assert pe.ad(R_e, T_G, R_G, T_G, pts, symmetric=False) == pe.add(R_e, T_G, R_G, T_G, pts)
    # 0.1 · 0.5 is exactly 0.05 in binary floating point; the test is strict (e < k·d)
    assert pe.bop_correct(0.0499, 0.5) and not pe.bop_correct(0.05, 0.5)


def test_iou_of_known_polygons():
    a = shapely.box(0, 0, 2, 2)
    assert pe.iou_polygons(a, shapely.box(1, 0, 3, 2)) == pytest.approx(1 / 3)  # 2 / (4 + 4 - 2)
    assert pe.iou_polygons(a, shapely.box(0.5, 0.5, 1.5, 1.5)) == pytest.approx(0.25)
    assert pe.iou_polygons(a, shapely.box(5, 5, 6, 6)) == 0.0
    assert pe.iou_polygons(shapely.Polygon(), shapely.Polygon()) == 0.0


def test_silhouette_of_a_cube_seen_head_on_is_its_front_square():
    cube = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    poly = pe.silhouette_polygon(cube.vertices, cube.faces, K, np.eye(3), [0.0, 0.0, 1.0])
    side = 600 * 0.1 / 0.95  # the front face is at z = 0.95
    assert poly.area == pytest.approx(side**2, rel=1e-9)
    minx, miny, maxx, maxy = poly.bounds
    assert (minx, miny, maxx, maxy) == pytest.approx(
        (320 - side / 2, 240 - side / 2, 320 + side / 2, 240 + side / 2)
    )


def test_iou_agrees_with_a_pixel_centre_rasterised_mask(torus):
    v, f = np.asarray(torus.vertices), np.asarray(torus.faces)
    R_e, t_e = rot(8.0, [1, 0.2, 0]) @ R_G, T_G + [0.006, -0.004, 0.01]
    us, vs = np.meshgrid(np.arange(W), np.arange(H))
    masks = {}
    for name, (R, t) in {"gt": (R_G, T_G), "est": (R_e, t_e)}.items():
        poly = pe.silhouette_polygon(v, f, K, R, t)
        poly_mask = shapely.contains_xy(poly, us, vs)
        ray_mask = pe.render_depth(v, f, K, R, t, W, H) > 0  # independent: ray casting at pixel centres
        agreement = (poly_mask & ray_mask).sum() / (poly_mask | ray_mask).sum()
        assert agreement >= 0.95, name
        masks[name] = ray_mask
    iou_mask = (masks["gt"] & masks["est"]).sum() / (masks["gt"] | masks["est"]).sum()
    iou_poly = pe.iou_silhouette(R_e, t_e, R_G, T_G, K, v, f)
    assert 0.3 < iou_poly < 0.95  # a real, partial overlap
    assert iou_poly == pytest.approx(iou_mask, abs=0.02)


def test_vsd_is_zero_for_the_gt_pose_and_one_for_a_disjoint_estimate(torus):
    v, f = np.asarray(torus.vertices), np.asarray(torus.faces)
    diameter = pe.model_diameter(v)
    depth_test = pe.render_depth(v, f, K, R_G, T_G, W, H)  # the scene is the object alone
    taus = np.arange(0.05, 0.51, 0.05)
    assert pe.vsd(R_G, T_G, R_G, T_G, depth_test, K, 0.015, taus, True, diameter, v, f) == [0.0] * 10
    far = T_G + [0.25, 0.0, 0.0]
    assert pe.vsd(R_G, far, R_G, T_G, depth_test, K, 0.015, taus, True, diameter, v, f) == [1.0] * 10
    # a pure depth offset of 0.2 diameters: the pixels seen in both fail tau <= 0.2 and pass tau > 0.2
    deep = T_G + [0.0, 0.0, 0.2 * diameter]
    e = pe.vsd(R_G, deep, R_G, T_G, depth_test, K, 0.015, taus, True, diameter, v, f)
    assert all(x > 0.9 for x in e[:3]) and all(x < e[0] for x in e[5:])


def test_bop_csv_round_trip_keeps_poses_and_converts_mm(tmp_path):
    ests = [
        bop_csv.BopEstimate(2, 3, 1, 0.9, R_G, T_G, 0.25),
        bop_csv.BopEstimate(2, 3, 5, 0.1, rot(3.0, [1, 0, 0]), np.array([-0.1, 0.2, 1.1]), 0.25),
    ]
    p = tmp_path / "m_lmo-test.csv"
    bop_csv.write_bop_csv(p, ests)
    first, second = p.read_text().splitlines()[:2]
    assert first == "scene_id,im_id,obj_id,score,R,t,time"
    assert second.split(",")[5].split()[2] == repr(0.6 * 1000)  # t is written in mm
    back = bop_csv.read_bop_csv(p)
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (
            b.scene_id,
            b.im_id,
            b.obj_id,
            b.score,
            b.time,
        )
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_allclose(a.t, b.t, rtol=1e-15)


def test_bop_csv_rejects_a_malformed_line(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("scene_id,im_id,obj_id,score,R,t,time\n2,3,1,1.0,1 0 0 0 1 0 0 0,0 0 1000,-1\n")
    with pytest.raises(ValueError, match="line 2: R must have 9 numbers"):
        bop_csv.read_bop_csv(p)


@pytest.mark.parametrize("deg", [0.0, 35.0, 80.0, 125.0])
def test_fast_silhouette_equals_the_plain_union_of_triangles(torus, deg):
    v, f = np.asarray(torus.vertices), np.asarray(torus.faces)
    R = rot(deg, [1.0, 0.3, 0.0]) @ R_G  # from face-on (a ring with a hole) to edge-on (self-occluding)
    fast = pe.silhouette_polygon(v, f, K, R, T_G, method="arrangement")
    plain = pe.silhouette_polygon(v, f, K, R, T_G, method="union")
    assert plain.area > 100
    assert fast.symmetric_difference(plain).area <= 1e-9 * plain.area
