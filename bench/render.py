"""Render: frames/s of keyloc's renderer (RGB + depth + mask, 640x480, a ~100k-face textured mesh) against a bare
pyrender loop on the same scene, in the same run, with MSAA off and on.

- MSAA off: keyloc `Renderer.render(rgb=True)` (one single-sample lit pass gives RGB, depth and mask) against a bare
  pyrender OffscreenRenderer whose framebuffer is patched to single-sample the same way, scene built once,
  `set_pose` per frame, mask = depth > 0.
- MSAA on: keyloc `render(antialias=True)` (a single-sample depth pass for the ground truth, then a 4x MSAA RGB
  pass) against stock pyrender (4x MSAA, one pass; its depth is then one MSAA sample, which keyloc refuses).
- The render op over the protocol (raw RGB, depth float32, mask uint8 buffers), a real scene_server process,
  against keyloc's in-process renderer: what the wire costs.
Rounds alternate keyloc / baseline (A B A B); each figure is the median of the per-round ratios. Goal >= 0.9.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import emit, median_ratio

from keyloc.render import gl

pyrender = gl.import_pyrender()

import trimesh  # noqa: E402
from PIL import Image  # noqa: E402

from keyloc.pixels import intrinsics  # noqa: E402
from keyloc.render.renderer import Renderer, SceneObject  # noqa: E402

W, H = 640, 480
K = intrinsics(572.4, 573.6, 325.3, 242.0)  # LM-O's Kinect


def textured_sphere(faces: int) -> trimesh.Trimesh:
    """A closed icosphere (20 * 4^k faces, the k nearest `faces`) with a random checker texture."""
    k = int(np.clip(np.rint(np.log(max(faces, 20) / 20) / np.log(4)), 0, 7))
    s = trimesh.creation.icosphere(subdivisions=k, radius=0.08)
    d = s.vertices / 0.08
    uv = np.column_stack(
        [(np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi)) % 1.0, np.arccos(np.clip(d[:, 2], -1, 1)) / np.pi]
    )
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, size=(16, 16, 3), dtype=np.uint8).repeat(32, 0).repeat(32, 1)
    vis = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    return trimesh.Trimesh(s.vertices, s.faces, visual=vis, process=False)


def poses(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.5, 0.8)])
        out.append((R, t))
    return out


class Bare:
    """The bare pyrender loop: scene built once, camera from K (with the same +0.5), set_pose per frame."""

    def __init__(self, mesh: trimesh.Trimesh, samples: int | None) -> None:
        self.r = pyrender.OffscreenRenderer(W, H)
        if samples is not None:
            gl.patch_renderer(self.r._renderer)
            gl.set_samples(self.r._renderer, samples)
        self.scene = pyrender.Scene(ambient_light=[0.3, 0.3, 0.3])
        self.node = self.scene.add(pyrender.Mesh.from_trimesh(mesh))
        cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=0.05, zfar=5.0)
        self.scene.add(cam, pose=np.diag([1.0, -1.0, -1.0, 1.0]))
        self.scene.add(pyrender.DirectionalLight(intensity=3.0), pose=np.diag([1.0, -1.0, -1.0, 1.0]))

    def frame(self, R, t):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        self.scene.set_pose(self.node, T)
        rgb, depth = self.r.render(self.scene)
        return rgb, depth, depth > 0

    def close(self):
        self.r.delete()


def rate(fn, ps) -> float:
    t0 = time.perf_counter()
    for R, t in ps:
        fn(R, t)
    return len(ps) / (time.perf_counter() - t0)


def compare(name, keyloc_fn, base_fn, rounds, frames, baseline_name, goal="ratio >= 0.9", notes=""):
    ps = poses(frames)
    keyloc_fn(*ps[0])  # warm-up: shader compile, upload
    base_fn(*ps[0])
    pairs = []
    for _ in range(rounds):
        a = rate(keyloc_fn, ps)
        b = rate(base_fn, ps)
        pairs.append((a, b))
    fig = float(np.median([a for a, _ in pairs]))
    base = float(np.median([b for _, b in pairs]))
    return emit(
        name,
        round(fig, 2),
        round(base, 2),
        "frames/s",
        goal,
        round(median_ratio(pairs), 3),
        notes,
        baseline_name,
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--faces", type=int, default=100_000, help="icosphere with the nearest 20*4^k faces (81920)"
    )
    a = ap.parse_args()
    rounds, frames = (1, 2) if a.quick else (5, 12)
    faces = 5_000 if a.quick else a.faces
    mesh = textured_sphere(faces)
    notes = f"{len(mesh.faces)} faces, textured, {W}x{H}, {gl.select_platform()}"
    r = Renderer(W, H)

    def keyloc_off(R, t):
        res = r.render([SceneObject(mesh, R, t)], K)
        return res.rgb, res.depth, res.instance > 0

    def keyloc_aa(R, t):
        res = r.render([SceneObject(mesh, R, t)], K, antialias=True)
        return res.rgb, res.depth, res.instance > 0

    bare = Bare(mesh, samples=0)
    compare(
        "render: keyloc vs bare pyrender, MSAA off",
        keyloc_off,
        bare.frame,
        rounds,
        frames,
        "bare pyrender, single-sample patch",
        notes=notes,
    )
    bare.close()
    bare = Bare(mesh, samples=None)
    compare(
        "render: keyloc (exact GT + AA RGB) vs bare pyrender, MSAA on",
        keyloc_aa,
        bare.frame,
        rounds,
        frames,
        "stock pyrender 4x MSAA",
        notes=notes + "; keyloc does 2 passes (GT depth + AA RGB)",
    )
    bare.close()

    from clients.services import start
    from protocol.typed import SceneClient

    svc = start("scene_server")
    try:
        c = SceneClient(svc.endpoint)
        path = "/tmp/keyloc_bench_render_sphere.ply"
        mesh.export(path)
        mesh_id = c.load_mesh(path=path, units="m", timeout_s=120)["mesh_id"]

        def over_wire(R, t):
            return c.render(
                mesh_id=mesh_id,
                K=K.tolist(),
                R=R.tolist(),
                t=t.tolist(),
                width=W,
                height=H,
                options={"encoding": "raw"},
                timeout_s=60,
            )

        compare(
            "render op over the protocol (raw buffers) vs in-process renderer",
            over_wire,
            keyloc_off,
            rounds,
            frames,
            "keyloc Renderer in-process",
            goal="report",
            notes=notes + "; PLY export drops the texture",
        )
        c.close()
    finally:
        svc.stop()
    r.close()


if __name__ == "__main__":
    main()
