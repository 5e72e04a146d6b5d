"""Pool rendering: views/s of keyloc's pool renderer against a bare single-sample pyrender loop rendering the same
windows, in the same run (disk writes excluded), and the render_pool op through a real scene service.

- keyloc: keyloc.control.pool.ViewRenderer.view(i): sample the view (randomize.sample_view: the frame's pose,
  intrinsics and its 1-3 randomized lights), place the 64-px-grid window, render RGB + depth (one single-sample
  pass in the renderer's persistent scene, back faces culled because the demo object passes the renderer's
  per-mesh culling test), cut the patch, ray-cast the keypoints' visibility.
- baseline: a bare pyrender OffscreenRenderer (single-sample framebuffer patch) with the scene built once, set_pose
  per view, the same window size and the same camera (K with the principal point shifted, + 0.5), the same lights
  count (one directional light), returning RGB and depth: what rendering alone costs.
- the op: render_pool without `out` (32 views per call, RGBA patches back as buffers) through a scene_server
  process, against the in-process renderer: what the service adds.
Rounds alternate keyloc / baseline; each figure is the median of the per-round ratios. Goal >= 0.9.
"""

from __future__ import annotations

import time

import numpy as np
from _common import bench_object, emit_rates, quick_mode

from keyloc.render import gl

pyrender = gl.import_pyrender()

from keyloc.assets import default_object_path  # noqa: E402
from keyloc.control.pool import ViewRenderer, hull_vertices, view_window  # noqa: E402
from keyloc.control.randomize import sample_frame  # noqa: E402

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


class Bare:
    """pyrender alone: one scene, one node, set_pose and a new camera per view, viewport resized per window."""

    def __init__(self, mesh) -> None:
        self.r = pyrender.OffscreenRenderer(128, 128)
        gl.patch_renderer(self.r._renderer)
        gl.set_samples(self.r._renderer, 0)
        self.scene = pyrender.Scene(ambient_light=[0.2, 0.2, 0.2])
        self.node = self.scene.add(pyrender.Mesh.from_trimesh(mesh))
        self.scene.add(pyrender.DirectionalLight(intensity=2.0), pose=GL_FROM_CV)
        self.cam = None

    def view(self, K, R, t, x0, y0, side):
        if self.cam is not None:
            self.scene.remove_node(self.cam)
        cam = pyrender.IntrinsicsCamera(
            K[0, 0], K[1, 1], K[0, 2] - x0 + 0.5, K[1, 2] - y0 + 0.5, znear=0.05, zfar=5.0
        )
        self.cam = self.scene.add(cam, pose=GL_FROM_CV)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        self.scene.set_pose(self.node, T)
        self.r.viewport_width = self.r.viewport_height = side
        return self.r.render(self.scene)

    def close(self) -> None:
        self.r.delete()


def main() -> None:
    quick = quick_mode()
    rounds, n = (1, 8) if quick else (7, 64)
    lm, cfg, kp, ks = bench_object()
    vr = ViewRenderer(lm.mesh, kp, cfg, seed=0)
    hull = hull_vertices(lm.mesh)
    frames = []
    for i in range(n):
        p = sample_frame(cfg, 0, i)
        R, t = p.pose()
        frames.append((p.K_array(), R, t, *view_window(hull, p.K_array(), R, t, 640, 480)))
    bare = Bare(lm.mesh)
    vr.view(0)
    bare.view(*frames[0])
    pairs = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for i in range(n):
            vr.view(i)
        a_rate = n / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for f in frames:
            bare.view(*f)
        b_rate = n / (time.perf_counter() - t0)
        pairs.append((a_rate, b_rate))
    emit_rates(
        "pool views: keyloc (render + GT ray cast + patch) vs bare pyrender, same windows",
        pairs,
        "views/s",
        "ratio >= 0.9",
        f"demo object 640x480, windows {min(f[5] for f in frames)}-{max(f[5] for f in frames)} px, one thread",
        "bare pyrender, single-sample",
    )
    bare.close()

    from clients.services import start
    from protocol.typed import SceneClient

    svc = start("scene_server")
    try:
        import json

        c = SceneClient(svc.endpoint)
        mesh_id = c.load_mesh(path=default_object_path(), units="m", timeout_s=120)["mesh_id"]
        args = {
            "mesh_id": mesh_id,
            "keypoints": json.loads(json.dumps(ks.to_json())),
            "config": cfg.to_json(),
        }
        batch = 32 if not quick else 8

        def op_rate() -> float:
            t0 = time.perf_counter()
            for s in range(0, n, batch):
                c.render_pool(**args, start=s, stop=min(n, s + batch), timeout_s=120)
            return n / (time.perf_counter() - t0)

        def local_rate() -> float:
            t0 = time.perf_counter()
            for i in range(n):
                vr.view(i)
            return n / (time.perf_counter() - t0)

        op_rate()
        pairs = [(op_rate(), local_rate()) for _ in range(max(1, rounds // 2))]
        emit_rates(
            "render_pool op (32 views per call, patches as buffers) vs the same renderer in-process",
            pairs,
            "views/s",
            "report",
            "a real scene_server process on loopback",
            "keyloc ViewRenderer in-process",
        )
        c.close()
    finally:
        svc.stop()
        vr.close()


if __name__ == "__main__":
    main()
