"""Shared bits of the benchmarks: each script ends by printing one `BENCH_RESULT {json}` line that
bench/run_all.py collects into bench/RESULTS.md."""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"


def median_ratio(pairs: list[tuple[float, float]]) -> float:
    """Median over (keyloc, baseline) pairs of keyloc / baseline (both 'higher is better' rates)."""
    return statistics.median(a / b for a, b in pairs)


def quick_mode() -> bool:
    """The benchmark's one flag, --quick (a few seconds, for the test suite)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    return ap.parse_args().quick


def one_thread() -> None:
    """torch and OpenCV on one thread each (the benchmarks measure one core)."""
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def bench_object():
    """The demo object in metres, its randomization (640x480, fx 615, upright at 0.25-0.4 m), every 14th vertex
    as keypoints and their KeypointSet: (LoadedMesh, RandomizationConfig, kp [N, 3] float64, KeypointSet)."""
    import numpy as np

    from keyloc.assets import default_object_path
    from keyloc.control.randomize import RandomizationConfig, for_mesh
    from keyloc.keypoints import Keypoint, KeypointSet, MeshRef
    from keyloc.mesh import load_mesh

    lm = load_mesh(default_object_path(), "m")
    cfg = for_mesh(RandomizationConfig(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5,
                                       distance_range_m=(0.25, 0.4), rotation_mode="upright"), lm.mesh)  # fmt: skip
    kp = np.asarray(lm.mesh.vertices, np.float64)[::14]
    ks = KeypointSet(MeshRef(lm.path, lm.sha256, lm.scale_to_m),
                     [Keypoint(f"kp{j}", [float(x) for x in p], None, "manual") for j, p in enumerate(kp)])  # fmt: skip
    return lm, cfg, kp, ks


def bench_pool_and_model(n_views: int, prefix: str, **views_kw):
    """bench_object's view pool of n_views views (seed 0) written to a new temporary folder (the manifest, then
    every 64-view shard) and read back as PoolViews(folder, **views_kw), and a default TwoStage model for the
    object: (LoadedMesh, RandomizationConfig, kp, PoolViews, TwoStage)."""
    import tempfile

    from clients.stream import object_geometry
    from keyloc.control.pool import PoolSpec, ViewRenderer, pool_manifest
    from keyloc.formats.pool import write_manifest
    from nn_server.two_stage.model import ObjectGeometry, TwoStage, TwoStageConfig
    from nn_server.two_stage.session import PoolViews

    lm, cfg, kp, ks = bench_object()
    folder = tempfile.mkdtemp(prefix=prefix)
    spec = PoolSpec(lm.sha256, "m", ks.sha256, cfg.to_json(), 0)
    write_manifest(folder, pool_manifest(spec, n_views, lm, ks.to_json(), "bench"), ks.to_json())
    vr = ViewRenderer(lm.mesh, kp, cfg, 0)
    for s in range((n_views + 63) // 64):
        vr.shard(folder, s, n_views)
    vr.close()
    views = PoolViews(folder, **views_kw)
    model = TwoStage(TwoStageConfig(), ks.names, ks.sha256, kp, ObjectGeometry(**object_geometry(lm)))
    return lm, cfg, kp, views, model


def emit_rates(
    name: str, pairs: list[tuple[float, float]], unit: str, goal: str, notes: str, baseline_name: str
):
    """emit() of paired rates: the medians of keyloc's and the baseline's (1 decimal) and the median ratio."""
    import numpy as np

    return emit(
        name,
        round(float(np.median([p[0] for p in pairs])), 1),
        round(float(np.median([p[1] for p in pairs])), 1),
        unit,
        goal,
        round(median_ratio(pairs), 3),
        notes,
        baseline_name,
    )


def emit(
    name: str,
    figure: float,
    baseline: float,
    unit: str,
    goal: str,
    ratio: float | None = None,
    notes: str = "",
    baseline_name: str = "",
) -> dict:
    row = {
        "name": name,
        "figure": figure,
        "baseline": baseline,
        "baseline_name": baseline_name,
        "unit": unit,
        "ratio": ratio if ratio is not None else (figure / baseline if baseline else float("nan")),
        "goal": goal,
        "notes": notes,
        "machine": machine(),
    }
    print("BENCH_RESULT " + json.dumps(row), flush=True)
    return row


def untrained_two_stage(overrides: dict | None = None):
    """An untrained two-stage model (TwoStageConfig defaults + overrides, min_score 0 so the keypoint stage always
    runs) on a box's 8 corners, with its KeypointSet, a 640x480 textured-noise image and its camera: the inputs of
    the latency benchmarks (timing does not depend on the weights)."""
    import cv2
    import numpy as np

    from clients.predictor import KeypointSet
    from keyloc.camera import Camera
    from keyloc.pixels import intrinsics
    from nn_server.two_stage.model import ObjectGeometry, TwoStage, TwoStageConfig

    xyz = np.array([[x, y, z] for x in (-0.04, 0.04) for y in (-0.025, 0.025) for z in (-0.015, 0.015)])
    names = [f"kp{i:02d}" for i in range(len(xyz))]
    cfg = TwoStageConfig.from_dict({**(overrides or {}), "min_score": 0.0})
    model = TwoStage(cfg, names, "0" * 64, xyz, ObjectGeometry(0.1, [0.0, 0.0, 0.0], 0.05, xyz.tolist()))
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (7, 7), 2)
    camera = Camera(K=intrinsics(600.0, 600.0, 319.5, 239.5), width=640, height=480)
    return model, KeypointSet(names, xyz, "0" * 64, None, 1.0), image, camera


def two_stage_pose_in_process(model, keypoints, image, camera, t: int) -> tuple[float, float]:
    """(nn s, pnp s) of image -> pose in this process: TwoStage.predict, then keyloc.convert.estimate's flow
    with the two-stage PnP (RANSAC over epnp_iterative at 5 px, then LM) and confidence, as the predictors run it."""
    import time

    from keyloc.convert import estimate as E

    nn_s = [0.0]

    def keypoints_of(box):
        t0 = time.perf_counter()
        r = model.predict(image, box, t=t, seed=0)
        nn_s[0] += time.perf_counter() - t0
        return r

    t0 = time.perf_counter()
    config = E.EstimateConfig(E.two_stage_spec(), E.TWO_STAGE_MIN_SCORE)
    E.estimate(keypoints_of, E.solve_in_process(keypoints.xyz, camera.K), keypoints.xyz, camera.K,
               (camera.width, camera.height), config)  # fmt: skip
    return nn_s[0], time.perf_counter() - t0 - nn_s[0]
