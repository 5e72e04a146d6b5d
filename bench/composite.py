"""Compositing on the training side: ms of one core per keypoint-stage crop (96x96 by default) (a pool view decoded from
its PNG, background, distractors, occluders, camera effects) against rendering that crop's full frame, and the
trainer's data-wait fraction with its producer thread (goals: <= 2 ms per crop; data wait <= 5 %).

- crop: the time of TwoStage.keypoint_sample on a view read from a pool on disk (PNG decode included), against
  the time of render_frame for the same view's full 640x480 frame (what "render every sample" would cost);
  the ratio is render / composite (how many composites one render buys).
- data wait: a StageLoop (compositing thread + training thread, the default CropNet, batch 16) runs for the
  budget; data_wait_fraction = time the trainer waited for a batch / its time in all.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
from _common import emit

from keyloc.render import gl

gl.import_pyrender()

import torch  # noqa: E402

from keyloc.assets import default_object_path  # noqa: E402
from keyloc.control.randomize import RandomizationConfig, for_mesh, sample_frame  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    import cv2

    cv2.setNumThreads(1)
    from clients.stream import object_geometry
    from keyloc.control.groundtruth import render_frame
    from keyloc.control.pool import PoolSpec, ViewRenderer, pool_manifest
    from keyloc.formats.pool import write_manifest
    from keyloc.keypoints import Keypoint, KeypointSet, MeshRef
    from keyloc.mesh import load_mesh
    from keyloc.render.renderer import Renderer
    from nn_server import composite as CP
    from nn_server.two_stage import StageLoop, TwoStage, TwoStageConfig
    from nn_server.view_training import PoolViews

    n_views, n_crops, budget = (64, 64, 4.0) if a.quick else (256, 1000, 40.0)
    lm = load_mesh(default_object_path(), "m")
    cfg = for_mesh(
        RandomizationConfig(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5,
                            distance_range_m=(0.25, 0.4), rotation_mode="upright"),
        lm.mesh,
    )  # fmt: skip
    kp = np.asarray(lm.mesh.vertices, np.float64)[::14]
    ks = KeypointSet(MeshRef(lm.path, lm.sha256, lm.scale_to_m),
                     [Keypoint(f"kp{j}", [float(x) for x in p], None, "manual") for j, p in enumerate(kp)])  # fmt: skip
    tmp = tempfile.mkdtemp(prefix="keyloc_bench_pool_")
    vr = ViewRenderer(lm.mesh, kp, cfg, 0)
    spec = PoolSpec(lm.sha256, "m", ks.sha256, cfg.to_json(), 0)
    write_manifest(tmp, pool_manifest(spec, n_views, lm, ks.to_json(), "bench"), ks.to_json())
    for s in range((n_views + 63) // 64):
        vr.shard(tmp, s, n_views)
    vr.close()
    views = PoolViews(tmp, cache=0)  # no cache: every crop decodes its PNG
    geo = object_geometry(lm)
    from nn_server.two_stage import ObjectGeometry

    model = TwoStage(TwoStageConfig(), ks.names, ks.sha256, kp, ObjectGeometry(**geo))
    bd = CP.Backdrops(None)
    rng = np.random.default_rng(0)
    for i in range(20):  # warm-up
        model.keypoint_sample(views.get(i % len(views)), rng, bd)
    t0 = time.perf_counter()
    for _ in range(n_crops):
        model.keypoint_sample(views.get(int(rng.integers(len(views)))), rng, bd)
    ms_crop = 1e3 * (time.perf_counter() - t0) / n_crops
    r = Renderer(640, 480)
    n_render = 8 if a.quick else 60
    render_frame(r, sample_frame(cfg, 0, 0), lm.mesh, kp)
    t0 = time.perf_counter()
    for i in range(n_render):
        render_frame(r, sample_frame(cfg, 0, i), lm.mesh, kp)
    ms_render = 1e3 * (time.perf_counter() - t0) / n_render
    r.close()
    emit(
        "composite: one keypoint-stage crop from a pool view (PNG decode included) vs rendering its full frame",
        round(ms_crop, 3),
        round(ms_render, 2),
        "ms",
        "<= 2 ms per crop",
        round(ms_render / ms_crop, 2),
        "one thread; ratio = full-frame render time / composite time",
        "render_frame 640x480 with ground truth",
    )

    def make(rng_):
        return model.keypoint_batch([views.get(int(i)) for i in rng_.integers(0, len(views), 16)], rng_, bd)

    loop = StageLoop("keypoints", model.kp, make, budget)
    loop.start()
    loop.join()
    st = loop.status()
    emit(
        "trainer data wait with its compositing thread (CropNet, batch 16)",
        round(100 * st["data_wait_fraction"], 2),
        5.0,
        "% of training time",
        "<= 5 %",
        round(st["data_wait_fraction"] / 0.05, 3),
        f"{st['steps_this_session']} steps in {budget:g} s; ratio = fraction / 5 % (below 1 meets the goal)",
        "goal",
    )


if __name__ == "__main__":
    main()
