"""Rendering agrees with OpenCV's pinhole model: exact depth, single-sample ground truth, instances, shadows."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from generate_fixtures import K_ASYM, rot, square_plane, textured_box
from scipy import ndimage

from keyloc.render import gl
from keyloc.render.renderer import Light, Renderer, SceneObject

W, H = 640, 480
DEPTH_TOL = 5e-6  # 24-bit depth precision at 1 m (the renderer fits znear/zfar to the scene: ~1e-7 here)


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(W, H)
    yield r
    r.close()


def analytic_plane_depth(K, R, t, width, height):
    """Depth z of the pixel-centre ray K^-1 [u, v, 1] hitting the plane through t with normal R[:, 2]."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    n = R[:, 2]
    return (n @ t) / (d @ n)


def interior(mask, px=1):
    """Pixels more than `px` pixels inside the silhouette."""
    return ndimage.binary_erosion(mask, iterations=px + 1)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_tilted_plane_depth_is_exact_at_every_interior_pixel(renderer, axis):
    R, t = rot(axis, 30.0), np.array([0.0, 0.0, 1.0])
    res = renderer.render([SceneObject(square_plane(), R, t)], K_ASYM, rgb=False)
    m = interior(res.depth > 0)
    assert m.sum() > 100_000
    err = np.abs(res.depth.astype(np.float64) - analytic_plane_depth(K_ASYM, R, t, W, H))[m]
    assert err.max() < DEPTH_TOL, f"max depth error {err.max():.3g} m (is the +0.5 pixel-centre shift lost?)"


@pytest.mark.parametrize("axis", ["x", "y"])
def test_depth_stays_exact_with_antialiased_rgb(renderer, axis):
    R, t = rot(axis, 30.0), np.array([0.0, 0.0, 1.0])
    res = renderer.render([SceneObject(square_plane(), R, t)], K_ASYM, rgb=True, antialias=True)
    m = interior(res.depth > 0)
    err = np.abs(res.depth.astype(np.float64) - analytic_plane_depth(K_ASYM, R, t, W, H))[m]
    assert err.max() < DEPTH_TOL
    assert res.rgb.shape == (H, W, 3) and res.rgb.dtype == np.uint8


def test_the_depth_test_detects_a_lost_half_pixel(renderer):
    """Rendering with the principal point off by 0.5 px (what omitting the fix amounts to) is far off.

    At 30 degrees and f = 600 px, half a pixel is tan(30)*0.5/600 m, about 0.5 mm at 1 m: 100x the tolerance."""
    R, t = rot("y", 30.0), np.array([0.0, 0.0, 1.0])
    K_bad = K_ASYM.copy()
    K_bad[0, 2] -= 0.5
    K_bad[1, 2] -= 0.5
    res = renderer.render([SceneObject(square_plane(), R, t)], K_bad, rgb=False)
    m = interior(res.depth > 0)
    err = np.abs(res.depth.astype(np.float64) - analytic_plane_depth(K_ASYM, R, t, W, H))[m]
    assert err.max() > 100 * DEPTH_TOL


def test_msaa_depth_would_be_millimetres_off(renderer):
    """The reason for single-sample ground truth: the same pass with pyrender's 4x MSAA storage is far off."""
    from pyrender.constants import RenderFlags

    R, t = rot("x", 30.0), np.array([0.0, 0.0, 1.0])
    obj = SceneObject(square_plane(), R, t)
    meshes = [renderer._pyrender_mesh(obj.mesh)]
    scene, _ = renderer._scene([obj], K_ASYM, meshes, [0, 0, 0, 1], (0, 0, 0), [])
    depth_ms = np.asarray(renderer._pass(scene, RenderFlags.DEPTH_ONLY, 4), np.float64)
    m = interior(depth_ms > 0)
    err = np.abs(depth_ms - analytic_plane_depth(K_ASYM, R, t, W, H))[m]
    assert err.max() > 50 * DEPTH_TOL


def test_instance_buffer_names_the_front_object(renderer):
    near = SceneObject(textured_box((0.1, 0.1, 0.1)), np.eye(3), np.array([0.0, 0.0, 0.6]), obj_id=7)
    far = SceneObject(square_plane(0.4), np.eye(3), np.array([0.0, 0.0, 1.0]), obj_id=3)
    res = renderer.render([far, near], K_ASYM, want_face_id=True)
    u, v = 300, 252  # the principal point sees the near box
    assert res.instance[v, u] == 2 and abs(res.depth[v, u] - 0.55) < 1e-6
    assert res.instance[100, 100] == 1 and abs(res.depth[100, 100] - 1.0) < 1e-6
    assert res.instance[0, 0] == 0 and res.depth[0, 0] == 0 and res.face_id[0, 0] == -1
    # the near box's front face (normal -z in the model = camera) is what the face-id buffer shows
    box = near.mesh
    assert box.face_normals[res.face_id[v, u]] == pytest.approx([0, 0, -1])
    assert set(np.unique(res.instance)) == {0, 1, 2}


def test_background_is_composited_behind_the_objects(renderer):
    bg = np.zeros((H, W, 3), np.uint8)
    bg[..., 1] = 200
    obj = SceneObject(textured_box(), rot("y", 20.0), np.array([0.0, 0.0, 0.8]))
    res = renderer.render([obj], K_ASYM, background=bg)
    assert np.all(res.rgb[res.instance == 0] == [0, 200, 0])
    res_aa = renderer.render([obj], K_ASYM, background=bg, antialias=True)
    far_from_edge = ~ndimage.binary_dilation(res.instance > 0, iterations=2)
    assert np.all(res_aa.rgb[far_from_edge] == [0, 200, 0])


def test_texture_colours_reach_the_rgb(renderer):
    """A texture-mapped box under ambient light only shows several distinct checker colours."""
    obj = SceneObject(textured_box(), rot("x", 10.0), np.array([0.0, 0.0, 0.7]))
    res = renderer.render([obj], K_ASYM, lights=[], ambient=(1.0, 1.0, 1.0))
    px = res.rgb[interior(res.instance > 0, 3)]
    assert len(np.unique(px // 32, axis=0)) >= 8


def test_shadows_render_under_numpy2(renderer):
    """Shadow mapping calls Scene.bounds (np.infty in pyrender 0.1.45); the box casts a darker patch."""
    assert "infty" in np.__dict__  # the shim
    box = SceneObject(textured_box((0.1, 0.1, 0.1)), np.eye(3), np.array([0.0, 0.0, 0.8]))
    floor = SceneObject(square_plane(0.6), rot("x", 180.0), np.array([0.0, 0.0, 1.0]))  # faces the camera
    light = Light("directional", direction=np.array([0.4, 0.3, 1.0]), intensity=5.0)
    lit = renderer.render([box, floor], K_ASYM, lights=[light], shadows=False)
    shadowed = renderer.render([box, floor], K_ASYM, lights=[light], shadows=True)
    floor_px = (shadowed.instance == 2) & (lit.instance == 2)
    darker = shadowed.rgb.astype(int).sum(-1) < lit.rgb.astype(int).sum(-1) - 30
    assert (darker & floor_px).sum() > 1000  # the shadow lands on the floor
    assert np.array_equal(shadowed.depth, lit.depth)


def test_resize_changes_the_output_size_and_stays_exact():
    r = Renderer(320, 240)
    try:
        R, t = rot("x", 30.0), np.array([0.0, 0.0, 1.0])
        K = np.array([[300.0, 0, 160.25], [0, 290.0, 120.75], [0, 0, 1]])
        a = r.render([SceneObject(square_plane(), R, t)], K, rgb=False)
        assert a.depth.shape == (240, 320)
        K2 = K * np.array([[2], [2], [1]])
        b = r.render([SceneObject(square_plane(), R, t)], K2, rgb=False, width=640, height=480)
        assert b.depth.shape == (480, 640)
        m = interior(b.depth > 0)
        assert np.abs(b.depth - analytic_plane_depth(K2, R, t, 640, 480))[m].max() < DEPTH_TOL
    finally:
        r.close()


def test_meshes_are_uploaded_once_and_reused(renderer):
    mesh = textured_box()
    obj = SceneObject(mesh, np.eye(3), np.array([0.0, 0.0, 0.8]))
    renderer.render([obj], K_ASYM)
    pm = renderer._pyrender_mesh(mesh)
    renderer.render([obj], K_ASYM)
    assert renderer._pyrender_mesh(mesh) is pm
    assert pm in renderer._r._renderer._meshes  # still in the GL context


def test_render_depth_matches_the_full_render(renderer):
    obj = SceneObject(textured_box(), rot("y", 40.0), np.array([0.02, -0.01, 0.7]))
    assert np.array_equal(renderer.render_depth([obj], K_ASYM), renderer.render([obj], K_ASYM).depth)


_OSMESA_SCRIPT = r"""
import numpy as np, sys
sys.path.insert(0, sys.argv[1])
from generate_fixtures import K_ASYM, rot, square_plane
from keyloc.render.renderer import Renderer, SceneObject
import os
assert os.environ["PYOPENGL_PLATFORM"] == "osmesa"
R, t = rot("x", 30.0), np.array([0.0, 0.0, 1.0])
r = Renderer(640, 480)
d = r.render([SceneObject(square_plane(), R, t)], K_ASYM, rgb=False).depth
u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
ray = np.stack([(u - K_ASYM[0, 2]) / K_ASYM[0, 0], (v - K_ASYM[1, 2]) / K_ASYM[1, 1], np.ones_like(u)], -1)
z = (R[:, 2] @ t) / (ray @ R[:, 2])
from scipy import ndimage
m = ndimage.binary_erosion(d > 0, iterations=2)
print("MAXERR", float(np.abs(d - z)[m].max()))
K2 = K_ASYM * np.array([[0.5], [0.5], [1]])
d2 = r.render([SceneObject(square_plane(), R, t)], K2, width=320, height=240).depth
print("RESIZED", d2.shape, int((d2 > 0).sum()))
"""


@pytest.mark.skipif(
    not gl.platform_available("osmesa"), reason="OSMesa missing: apt-get install -y libosmesa6"
)
def test_osmesa_platform_renders_exact_depth():
    env = dict(os.environ, PYOPENGL_PLATFORM="osmesa")
    here = Path(__file__).resolve().parent
    out = subprocess.run(
        [sys.executable, "-c", _OSMESA_SCRIPT, str(here)],
        cwd=here.parent,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    err = float(out.stdout.split("MAXERR")[1].split()[0])
    assert err < DEPTH_TOL
    assert "RESIZED (240, 320)" in out.stdout


def test_select_platform_keeps_an_explicit_choice(monkeypatch):
    monkeypatch.setenv("PYOPENGL_PLATFORM", "osmesa")
    assert gl.select_platform() == "osmesa"


def test_missing_gl_names_the_packages(monkeypatch):
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.setattr(gl, "platform_available", lambda name: False)
    with pytest.raises(RuntimeError, match="libegl1 libegl-mesa0 libgl1-mesa-dri.*libosmesa6"):
        gl.select_platform()


def test_back_face_culling_is_used_only_where_it_cannot_change_the_result(renderer):
    import trimesh

    box = trimesh.creation.box(extents=(0.2, 0.15, 0.1))
    inverted = trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False)  # inward normals
    R, t = rot("x", 25.0) @ rot("y", 35.0), np.array([0.0, 0.0, 0.7])
    d_box = renderer.render([SceneObject(box, R, t)], K_ASYM, rgb=False).depth
    assert renderer._cull_frame  # closed, outward, camera outside: culled
    d_inv = renderer.render([SceneObject(inverted, R, t)], K_ASYM, rgb=False).depth
    assert not renderer._cull_frame  # culling would show the far side: drawn double-sided
    never = Renderer(W, H, cull="never")
    try:
        d_never = never.render([SceneObject(box, R, t)], K_ASYM, rgb=False).depth
    finally:
        never.close()
    assert np.array_equal(d_box, d_never)
    # reversed winding interpolates in another vertex order: same pixels, depth equal to float32 rounding
    assert np.array_equal(d_inv > 0, d_never > 0) and np.abs(d_inv - d_never).max() < 1e-6
