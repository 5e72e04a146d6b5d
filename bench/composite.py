"""Compositing on the training side: ms of one core per keypoint-stage crop (96x96 by default) (a pool view decoded from
its PNG, background, distractors, occluders, camera effects) against rendering that crop's full frame, and the
trainer's data-wait fraction with its producer thread (goals: <= 2 ms per crop; data wait <= 5 %).

- crop: the time of TwoStage.keypoint_sample on a view read from a pool on disk (PNG decode included), against
  the time of render_frame for the same view's full 640x480 frame (what "render every sample" would cost);
  the ratio is render / composite (how many composites one render buys). The notes add the time from a view
  already decoded (training keeps an LRU of decoded views).
- data wait: a StageLoop (compositing thread + training thread, the default CropNet, batch 16) runs for the
  budget; data_wait_fraction = time the trainer waited for a batch / its time in all.
"""

from __future__ import annotations

import shutil
import time

import numpy as np
from _common import bench_pool_and_model, emit, one_thread, quick_mode

from keyloc.render import gl

gl.import_pyrender()

from keyloc.control.randomize import sample_frame  # noqa: E402


def main() -> None:
    quick = quick_mode()
    one_thread()
    from keyloc.control.groundtruth import render_frame
    from keyloc.render.renderer import Renderer
    from nn_server.two_stage import composite as CP
    from nn_server.two_stage.model import StageLoop

    n_views, n_crops, budget = (64, 64, 4.0) if quick else (256, 1000, 40.0)
    # no cache: every crop decodes its PNG
    lm, cfg, kp, views, model = bench_pool_and_model(n_views, "keyloc_bench_pool_", cache=0)
    bd = CP.Backdrops(None)
    rng = np.random.default_rng(0)
    for i in range(20):  # warm-up
        model.keypoint_sample(views.get(i % len(views)), rng, bd)
    t0 = time.perf_counter()
    for _ in range(n_crops):
        model.keypoint_sample(views.get(int(rng.integers(len(views)))), rng, bd)
    ms_crop = 1e3 * (time.perf_counter() - t0) / n_crops
    decoded = [views.get(i) for i in range(min(len(views), 128))]  # as training holds them (its view cache)
    t0 = time.perf_counter()
    for _ in range(n_crops):
        model.keypoint_sample(decoded[int(rng.integers(len(decoded)))], rng, bd)
    ms_cached = 1e3 * (time.perf_counter() - t0) / n_crops
    r = Renderer(640, 480)
    n_render = 8 if quick else 60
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
        f"one thread; ratio = full-frame render time / composite time; {ms_cached:.3f} ms from a decoded view",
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
    shutil.rmtree(views.pool.root, ignore_errors=True)  # the temporary pool bench_pool_and_model wrote


if __name__ == "__main__":
    main()
