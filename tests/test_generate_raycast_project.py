"""Raycasting gives exact analytic hits and agrees with the renderer; projection gets visibility codes right."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from generate_fixtures import K_ASYM, rot, square_plane, textured_box
from scipy import ndimage

from keyloc.camera import pixel_rays
from keyloc.generate.project import (
    project_keypoints,
)
from keyloc.generate.raycast import raycast
from keyloc.pixels import Vis
from keyloc.render.renderer import Renderer, SceneObject

W, H = 640, 480
EXT = np.array([0.2, 0.15, 0.1])
R_BOX = rot("x", 25.0) @ rot("y", -35.0)
T_BOX = np.array([0.02, -0.01, 0.7])


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(W, H)
    yield r
    r.close()


def slab_hit(o, d, half):
    """Analytic first hit of ray o + s d on the axis-aligned box [-half, half]: (s, outward normal) or None."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
    s_in, s_out = tmin.max(), tmax.min()
    if s_in > s_out or s_out <= 0:
        return None
    axis = int(np.argmax(tmin))
    n = np.zeros(3)
    n[axis] = -np.sign(d[axis])
    return s_in, n


def test_box_raycast_gives_the_exact_analytic_hit():
    box = trimesh.creation.box(extents=EXT)
    rng = np.random.default_rng(0)
    uv = np.column_stack([rng.uniform(200, 420, 400), rng.uniform(150, 350, 400)])
    res = raycast(box, K_ASYM, R_BOX, T_BOX, uv)
    o = -R_BOX.T @ T_BOX
    dirs = pixel_rays(uv, K_ASYM) @ R_BOX
    n_hit = 0
    for i in range(len(uv)):
        ref = slab_hit(o, dirs[i], EXT / 2)
        assert res.hit[i] == (ref is not None)
        if ref is None:
            continue
        n_hit += 1
        s, normal = ref
        np.testing.assert_allclose(res.xyz[i], o + s * dirs[i], atol=1e-12)
        np.testing.assert_allclose(res.normal[i], normal, atol=1e-12)
        assert res.z[i] == pytest.approx(s, abs=1e-12)  # the camera depth: dirs have camera z = 1
    assert n_hit > 200


def test_a_miss_is_reported_not_raised():
    box = trimesh.creation.box(extents=EXT)
    res = raycast(box, K_ASYM, R_BOX, T_BOX, np.array([[5.0, 5.0]]))
    assert not res.hit[0] and res.face[0] == -1 and np.isnan(res.xyz[0]).all()


@pytest.mark.parametrize(
    "mesh_fn", [textured_box, lambda: trimesh.creation.icosphere(subdivisions=4, radius=0.1)]
)
def test_raycast_agrees_with_the_face_id_buffer(renderer, mesh_fn):
    mesh = mesh_fn()
    res = renderer.render([SceneObject(mesh, R_BOX, T_BOX)], K_ASYM, rgb=False, want_face_id=True)
    m = ndimage.binary_erosion(res.instance > 0, iterations=2)
    vs, us = np.nonzero(m)
    rc = raycast(mesh, K_ASYM, R_BOX, T_BOX, np.column_stack([us, vs]).astype(np.float64))
    assert rc.hit.all()
    agree = (rc.face == res.face_id[vs, us]).mean()
    assert agree >= 0.995, f"face agreement {agree:.4%}"
    assert np.abs(rc.z - res.depth[vs, us]).max() < 5e-6  # the raycast depth is the rendered depth


def _two_object_scene(renderer):
    box = textured_box((0.1, 0.1, 0.1))
    floor = square_plane(0.4)
    objs = [
        SceneObject(box, np.eye(3), np.array([0.0, 0.0, 0.6])),
        SceneObject(floor, rot("x", 180.0), np.array([0.0, 0.0, 1.0])),
    ]
    res = renderer.render(objs, K_ASYM, rgb=False)
    return objs, res


def test_projection_visibility_codes(renderer):
    objs, res = _two_object_scene(renderer)
    # box (object 1): front face centre visible, back face centre self-occluded; far off-axis: outside
    box_pts = np.array([[0.0, 0.0, -0.05], [0.0, 0.0, 0.05], [0.02, 0.03, -0.05], [5.0, 0.0, 0.0]])
    _, _, vis = project_keypoints(box_pts, K_ASYM, objs[0].R, objs[0].t, res.depth, res.instance, 1, tol=1e-3)
    assert vis.tolist() == [Vis.VISIBLE, Vis.SELF_OCCLUDED, Vis.VISIBLE, Vis.OUTSIDE]
    # floor (object 2): a point behind the box is occluded by it, one beside it is visible
    floor_pts = np.array([[0.0, 0.0, 0.0], [0.25, 0.2, 0.0]])
    depth_self = renderer.render_depth([objs[1]], K_ASYM)
    uv, z, vis = project_keypoints(
        floor_pts, K_ASYM, objs[1].R, objs[1].t, res.depth, res.instance, 2, tol=1e-3, depth_self=depth_self
    )
    assert vis.tolist() == [Vis.OCCLUDED, Vis.VISIBLE]
    np.testing.assert_allclose(z, [1.0, 1.0])
    _, _, vis2 = project_keypoints(
        floor_pts, K_ASYM, objs[1].R, objs[1].t, res.depth, res.instance, 2, tol=1e-3
    )
    assert vis2.tolist() == [Vis.OCCLUDED, Vis.VISIBLE]  # without depth_self: the box is in front


def test_projection_without_depth_is_unknown_inside_the_image():
    pts = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.0]])
    uv, z, vis = project_keypoints(pts, K_ASYM, np.eye(3), np.zeros(3), width=W, height=H)
    assert vis.tolist() == [Vis.UNKNOWN, Vis.OUTSIDE]
    assert uv[0].tolist() == [300.25, 251.75]
