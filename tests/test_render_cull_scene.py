"""The renderer's speed-ups keep its output: back faces are culled only on meshes where a measured test shows it
cannot change what is seen, the persistent scene renders a frame as a fresh renderer would, and the pool's frame
sampler draws the frame's own values (keyloc/render/renderer.py, keyloc/control/randomize.py)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from keyloc.assets import default_object_path
from keyloc.pixels import intrinsics
from keyloc.render.renderer import Light, Renderer, SceneObject


@pytest.fixture(scope="module")
def demo():
    from keyloc.control.randomize import RandomizationConfig, for_mesh
    from keyloc.mesh import load_mesh

    lm = load_mesh(default_object_path(), "m")
    cfg = for_mesh(RandomizationConfig(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5,
                                       distance_range_m=(0.25, 0.4), rotation_mode="so3"), lm.mesh)  # fmt: skip
    return lm.mesh, cfg


def _open_box() -> trimesh.Trimesh:
    """A box without its +z lid: open, so from above culling would show the inside's far walls or nothing."""
    box = trimesh.creation.box(extents=(0.2, 0.15, 0.1))
    up = box.triangles_center[:, 2] > 0.049
    return trimesh.Trimesh(box.vertices, box.faces[~up], process=False)


def test_a_mesh_with_an_open_side_is_drawn_double_sided_and_renders_as_without_culling():
    mesh = _open_box()
    assert not mesh.is_watertight
    K = intrinsics(500.0, 500.0, 159.5, 119.5)
    views = [(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 0.6]))]  # looking down into the opening
    views += [(trimesh.transformations.rotation_matrix(a, [1, 0, 0])[:3, :3], np.array([0.02, -0.01, 0.6]))
              for a in (0.4, 2.0, 3.0)]  # fmt: skip
    auto, never = Renderer(320, 240), Renderer(320, 240, cull="never")
    try:
        assert not auto._culling_is_safe(mesh)
        for R, t in views:
            a = auto.render([SceneObject(mesh, R, t)], K)
            assert not auto._cull_frame
            b = never.render([SceneObject(mesh, R, t)], K)
            assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)
    finally:
        auto.close()
        never.close()


def test_the_demo_object_open_at_t_junctions_is_culled_and_keeps_its_silhouette_and_depth(demo):
    from keyloc.control.groundtruth import frame_lights
    from keyloc.control.pool import hull_vertices, view_window
    from keyloc.control.randomize import sample_view

    mesh, cfg = demo
    assert not mesh.is_watertight  # parts meeting in T-junctions: the closed-mesh rule alone would not cull
    hull = hull_vertices(mesh)
    auto, never = Renderer(128, 128), Renderer(128, 128, cull="never")
    n_obj = n_changed = n_col = 0
    try:
        for i in range(60):  # held-out views: the culling test renders its own, on a sphere of directions
            p = sample_view(cfg, 5, i)
            R, t = p.pose()
            x0, y0, S = view_window(hull, p.K, R, t, 640, 480)
            Kw = p.K.copy()
            Kw[0, 2] -= x0
            Kw[1, 2] -= y0
            kw = dict(lights=frame_lights(p), ambient=tuple(p.ambient), width=S, height=S)
            a = auto.render([SceneObject(mesh, R, t)], Kw, **kw)
            assert auto._cull_frame
            b = never.render([SceneObject(mesh, R, t)], Kw, **kw)
            seen = (a.depth > 0) != (b.depth > 0)
            seen |= np.abs(a.depth - b.depth) > 1e-4 * b.depth
            n_obj += int((b.depth > 0).sum())
            n_changed += int(seen.sum())
            n_col += int(((a.rgb != b.rgb).any(axis=-1) & ~seen).sum())
    finally:
        auto.close()
        never.close()
    # what is seen changes on a crack's pixel now and then (4 in 5.9 million over 300 views); the colour where a
    # back face tied in depth with a front face (64 in 5.9 million)
    assert n_changed <= 1e-5 * n_obj and n_col <= 1e-4 * n_obj, (n_changed, n_col, n_obj)


def test_one_renderer_renders_a_sequence_of_changing_frames_as_fresh_renderers_do():
    box = trimesh.creation.box(extents=(0.1, 0.08, 0.06))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
    K = intrinsics(300.0, 300.0, 79.5, 59.5)
    lights = [
        [Light(kind="directional", direction=np.array([0.2, 0.1, 1.0]), intensity=2.0)],
        [Light(kind="spot", position=np.array([0.1, 0.0, 0.0]), direction=np.array([-0.1, 0.0, 1.0]),
               intensity=4.0, inner_cone_angle=0.1, outer_cone_angle=0.5),
         Light(kind="point", position=np.array([-0.1, 0.1, 0.1]), intensity=3.0)],
        [],
        [Light(kind="point", position=np.array([0.0, -0.1, 0.0]), intensity=1.0),
         Light(kind="directional", direction=np.array([-0.3, 0.2, 1.0]), intensity=1.5, color=np.array([1, 0.8, 0.6])),
         Light(kind="spot", position=np.array([0.0, 0.1, 0.0]), direction=np.array([0.0, -0.2, 1.0]),
               intensity=2.0, inner_cone_angle=0.2, outer_cone_angle=0.3)],
    ]  # fmt: skip
    frames = []
    for k in range(8):
        R = trimesh.transformations.rotation_matrix(0.7 * k, [1.0, 0.5, 0.2])[:3, :3]
        objs = [SceneObject(box, R, np.array([0.01 * k, 0.0, 0.4]))]
        if k % 3 == 1:
            objs.append(SceneObject(ball, np.eye(3), np.array([-0.05, 0.03, 0.3])))
        if k % 4 == 2:
            objs = objs[::-1]
        frames.append((objs, lights[k % len(lights)], (0.05 * (k % 3), 0.1, 0.2), bool(k % 2)))
    shared = Renderer(160, 120)
    try:
        for objs, li, amb, face_id in frames:
            a = shared.render(objs, K, lights=li, ambient=amb, want_face_id=face_id)
            fresh = Renderer(160, 120)
            try:
                b = fresh.render(objs, K, lights=li, ambient=amb, want_face_id=face_id)
            finally:
                fresh.close()
            assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)
            assert np.array_equal(a.instance, b.instance)
            assert (a.face_id is None and b.face_id is None) or np.array_equal(a.face_id, b.face_id)
    finally:
        shared.close()


def test_the_pool_sampler_draws_the_frames_own_pose_intrinsics_and_lights(demo):
    import dataclasses

    from keyloc.control.randomize import sample_frame, sample_view

    _, cfg = demo
    for mode in ("so3", "upright", "bounds"):
        c = dataclasses.replace(cfg, rotation_mode=mode, n_lights_range=(0, 3), focal_jitter=0.05,
                                principal_jitter_px=2.0)  # fmt: skip
        for i in range(40):
            f, v = sample_frame(c, 9, i), sample_view(c, 9, i)
            assert v.K.tolist() == f.K and v.R.tolist() == f.R and v.t.tolist() == f.t
            assert (
                v.lights == f.lights and v.ambient == f.ambient and (v.width, v.height) == (f.width, f.height)
            )
