"""Shared bits of the benchmarks: each script ends by printing one `BENCH_RESULT {json}` line that
bench/run_all.py collects into bench/RESULTS.md."""

from __future__ import annotations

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
    from nn_server.two_stage import ObjectGeometry, TwoStage, TwoStageConfig

    xyz = np.array([[x, y, z] for x in (-0.04, 0.04) for y in (-0.025, 0.025) for z in (-0.015, 0.015)])
    names = [f"kp{i:02d}" for i in range(len(xyz))]
    cfg = TwoStageConfig.from_dict({**(overrides or {}), "min_score": 0.0})
    model = TwoStage(cfg, names, "0" * 64, xyz, ObjectGeometry(0.1, [0.0, 0.0, 0.0], 0.05, xyz.tolist()))
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (7, 7), 2)
    camera = Camera(K=[[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]], width=640, height=480)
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
