"""keyloc generate frames/s (1 and 2 workers) against a bare pyrender loop on the same object and poses.

keyloc's figure is the whole pipeline per frame: sampling, background, lights, distractors/occluders, the RGB +
depth + instance pass, the object's own depth pass, exact keypoint visibility (ray casting), five PNG files
and the JSON record. The bare loop renders RGB + depth of the object alone with pyrender's defaults (4x MSAA on
EGL) at the same poses and writes nothing: it is what one renderer does with no ground truth at all.
Steady rates exclude each worker's first frame (process start, mesh load, GL context).

    python bench/generate.py            # 640x480, LM-O ape model if shared/data is present, else a box
    python bench/generate.py --quick    # a few seconds
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, emit  # noqa: E402

from keyloc.render.gl import default_platform  # noqa: E402

default_platform()
os.environ.setdefault("LP_NUM_THREADS", "1")


def _object(tmp: Path):
    sys.path.insert(0, str(REPO / "tests"))
    from _control_common import write_object

    shared = REPO.parent / "shared" / "data" / "lmo_bop_subset" / "models" / "obj_000001.ply"
    mesh_path, kp_path, _ = write_object(tmp)
    if shared.exists():
        import trimesh

        from keyloc.mesh import load_mesh

        lm = load_mesh(shared, "mm")
        pts, _ = trimesh.sample.sample_surface(lm.mesh, 12, seed=0)
        from _control_common import write_keypoints

        write_keypoints(kp_path, lm, pts)
        return shared, kp_path, "mm", "LM-O ape (5841 vertices, vertex colours)"
    return mesh_path, kp_path, "m", "two-box test object"


def bare_pyrender(mesh_path, units, cfg, n: int, seed: int) -> float:
    from keyloc.render import gl

    pyrender = gl.import_pyrender()
    import numpy as np

    from keyloc.control.randomize import for_mesh, sample_frame
    from keyloc.mesh import load_mesh

    mesh = load_mesh(mesh_path, units).mesh
    cfg = for_mesh(cfg, mesh)
    r = pyrender.OffscreenRenderer(cfg.width, cfg.height)
    scene = pyrender.Scene(ambient_light=np.full(3, 0.3))
    node = scene.add(pyrender.Mesh.from_trimesh(mesh))
    cam = pyrender.IntrinsicsCamera(cfg.fx, cfg.fy, cfg.cx, cfg.cy, znear=0.05, zfar=10.0)
    scene.add(cam, pose=np.diag([1.0, -1.0, -1.0, 1.0]))
    scene.add(pyrender.DirectionalLight(intensity=3.0), pose=np.diag([1.0, -1.0, -1.0, 1.0]))
    poses = []
    for i in range(n + 1):
        p = sample_frame(cfg, seed, i)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = p.pose()
        poses.append(T)
    r.render(scene)
    t0 = time.perf_counter()
    for T in poses[1:]:
        scene.set_pose(node, T)
        r.render(scene)
    dt = time.perf_counter() - t0
    r.delete()
    return n / dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("-n", type=int, default=None)
    a = ap.parse_args(argv)
    from keyloc.control.generate import generate
    from keyloc.control.randomize import RandomizationConfig

    n = a.n or (6 if a.quick else 60)
    cfg = (
        RandomizationConfig(width=320, height=240, fx=286.2, fy=286.8, cx=159.6, cy=119.5)
        if a.quick
        else RandomizationConfig()
    )
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        mesh_path, kp_path, units, what = _object(tmp)
        bare = [bare_pyrender(mesh_path, units, cfg, n, 0)]
        s1 = generate(mesh_path, kp_path, n, tmp / "w1", workers=1, config=cfg, units=units, progress=False)
        s2 = generate(mesh_path, kp_path, n, tmp / "w2", workers=2, config=cfg, units=units, progress=False)
        bare.append(bare_pyrender(mesh_path, units, cfg, n, 1))
    b = statistics.median(bare)
    print(f"object: {what}; {cfg.width}x{cfg.height}; {n} frames per run; {os.cpu_count()} CPU cores")
    print(
        f"bare pyrender (RGB+depth, no GT, no files): {b:.2f} frames/s (runs: {', '.join(f'{x:.2f}' for x in bare)})"
    )
    for w, s in ((1, s1), (2, s2)):
        print(
            f"keyloc generate, {w} worker(s): steady {s['steady_frames_per_s']:.2f} frames/s, "
            f"overall {s['frames_per_s']:.2f} frames/s incl. start-up; ratio to bare {s['steady_frames_per_s'] / b:.2f}"
        )
    note = f"{what}, {cfg.width}x{cfg.height}, {n} frames; 2 workers on {os.cpu_count()} shared cores"
    emit(
        "generate_1_worker",
        s1["steady_frames_per_s"],
        b,
        "frames/s",
        "report (vs bare pyrender)",
        notes=note,
        baseline_name="bare pyrender RGB+depth",
    )
    emit(
        "generate_2_workers",
        s2["steady_frames_per_s"],
        b,
        "frames/s",
        "report (vs bare pyrender)",
        notes=note,
        baseline_name="bare pyrender RGB+depth",
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
