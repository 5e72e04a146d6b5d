"""Raycast: one click end to end over the protocol, 10,000 rays in one call, and embree against trimesh's numpy
engine, on a ~100k-face mesh (icosphere, 81,920 faces), in the same run.

1. One click: `raycast` with `uv: [u, v]` to a real scene_server process (JSON in, JSON out), median latency,
   against the in-process call of the same library function (what the wire and the service add).
2. 10,000 rays in one call (`uv` float64 buffer in, hit/xyz/normal/face/z buffers out): rays/s, against the same
   rays in-process.
3. The engines: embree (trimesh.ray.ray_pyembree) rays/s against trimesh.ray.ray_triangle (pure numpy) on a few
   rays; the issue measured about 40 ms per ray for numpy and about 2 M rays/s for embree.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from _common import emit

from keyloc.generate.raycast import camera_rays_model, raycast
from keyloc.pixels import intrinsics

K = intrinsics(572.4, 573.6, 325.3, 242.0)  # LM-O's Kinect
R = np.eye(3)
T = np.array([0.0, 0.0, 0.5])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    clicks, n_rays, n_numpy, reps = (5, 2000, 2, 2) if a.quick else (50, 10_000, 10, 5)
    mesh = trimesh.creation.icosphere(subdivisions=4 if a.quick else 6, radius=0.08)
    notes = f"{len(mesh.faces)} faces"
    rng = np.random.default_rng(0)
    uv = np.column_stack([rng.uniform(230, 420, n_rays), rng.uniform(150, 330, n_rays)])
    raycast(mesh, K, R, T, uv[:10])  # builds the embree scene

    from clients.services import start
    from protocol.typed import SceneClient

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "sphere.ply"
        mesh.export(path)
        svc = start("scene_server")
        try:
            c = SceneClient(svc.endpoint)
            mesh_id = c.load_mesh(path=path, units="m", timeout_s=120)["mesh_id"]
            base = {"mesh_id": mesh_id, "K": K.tolist(), "R": R.tolist(), "t": T.tolist()}
            c.raycast(**base, uv=[320.0, 240.0])  # warm-up (embree scene in the service)
            wire, local = [], []
            for i in range(clicks):
                u = uv[i].tolist()
                t0 = time.perf_counter()
                c.raycast(**base, uv=u)  # a list: JSON in args
                wire.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                raycast(mesh, K, R, T, uv[i : i + 1])
                local.append(time.perf_counter() - t0)
            w_ms, l_ms = 1e3 * statistics.median(wire), 1e3 * statistics.median(local)
            emit(
                "raycast: one click over the protocol",
                round(w_ms, 3),
                round(l_ms, 3),
                "ms (median)",
                "report; interactive (< 50 ms)",
                round(l_ms / w_ms, 3),
                notes,
                "same call in-process",
            )
            rates_w, rates_l = [], []
            for _ in range(reps):
                t0 = time.perf_counter()
                res, bufs = c.raycast(**base, uv=uv, timeout_s=60)  # an array: the uv buffer
                rates_w.append(n_rays / (time.perf_counter() - t0))
                t0 = time.perf_counter()
                raycast(mesh, K, R, T, uv)
                rates_l.append(n_rays / (time.perf_counter() - t0))
            fw, fl = statistics.median(rates_w), statistics.median(rates_l)
            emit(
                f"raycast: {n_rays} rays in one call over the protocol",
                round(fw),
                round(fl),
                "rays/s",
                "report",
                round(fw / fl, 3),
                notes + f", {res['n_hit']} hits",
                "same rays in-process",
            )
            c.close()
        finally:
            svc.stop()

    origin, dirs = camera_rays_model(uv[:n_numpy], K, R, T)
    origins = np.repeat(origin[None], n_numpy, axis=0)
    slow = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    t0 = time.perf_counter()
    slow.intersects_first(origins, dirs)
    numpy_rate = n_numpy / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    raycast(mesh, K, R, T, uv)
    embree_rate = n_rays / (time.perf_counter() - t0)
    emit(
        "raycast engine: embree vs trimesh numpy",
        round(embree_rate),
        round(numpy_rate, 2),
        "rays/s",
        "embree >> numpy",
        round(embree_rate / numpy_rate, 1),
        notes,
        "trimesh.ray.ray_triangle",
    )


if __name__ == "__main__":
    main()
