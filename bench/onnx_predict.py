"""Image -> pose latency of the two-stage estimator on onnxruntime (clients/onnx_predict.py: OnnxPredictor.predict,
what `keyloc predict --runtime onnx` runs per image) against the torch path in the same process
(TwoStage.predict + the same two-stage solve_pnp: RANSAC over epnp_iterative at 5 px, then LM).

Both run the default two-stage model (CropNet on a 96x96 crop, CentreNet on 160x120) with untrained weights
(timing does not depend on them; min_score 0 so that the keypoint stage always runs), 8 keypoints, on a 640x480
image, one thread each (KEYLOC_THREADS=1), fp32. Pairs are interleaved (the order alternating round by round) and
the reported ratio is the median over pairs of onnx / torch latency (< 1: onnxruntime is faster).

    python bench/onnx_predict.py            # 15 pairs at t = 1 and at t = 20
    python bench/onnx_predict.py --quick    # the tiny test model, 3 pairs at t = 1 (a few seconds)
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("KEYLOC_THREADS", "1")

import numpy as np  # noqa: E402
from _common import emit, two_stage_pose_in_process, untrained_two_stage  # noqa: E402

TINY = {
    "crop_size": 64,
    "localizer_hw": [60, 80],
    "keypoint_model": {"name": "cropnet", "stem": 8, "widths": [8, 16, 16], "decoder": 16},
    "localizer_model": {"name": "centernet", "stem": 8, "widths": [8, 8, 16], "decoder": 8},
}


def make_model(tmp: Path, quick: bool):
    """An untrained two-stage model (default or tiny), its ONNX export, a 640x480 image and its camera."""
    from nn_server.export import export_two_stage

    model, keypoints, image, camera = untrained_two_stage(TINY if quick else None)
    export_two_stage(model, tmp / "onnx")
    return model, keypoints, image, camera


def measure(model, keypoints, image: np.ndarray, camera, onnx_dir: Path, t: int, pairs: int) -> tuple:
    """(onnx median s, torch median s, median of the pairs' onnx/torch ratios) over `pairs` interleaved pairs
    of image -> pose, after one warm-up call of each."""
    from clients.onnx_predict import OnnxPredictor
    from clients.predictor import PredictConfig

    def torch_path() -> float:
        return sum(two_stage_pose_in_process(model, keypoints, image, camera, t))

    with OnnxPredictor(onnx_dir, keypoints, PredictConfig(mc=t)) as pred:

        def onnx_path() -> float:
            t0 = time.perf_counter()
            res = pred.predict(image, camera)
            if not res["found"]:
                raise RuntimeError(f"the onnx runtime found no object: {res['reason']}")
            return time.perf_counter() - t0

        onnx_path(), torch_path()  # warm-up: first calls allocate
        got = []
        for i in range(pairs):
            if i % 2 == 0:  # alternate the order: neither path always runs on a warmer cache
                o = onnx_path()
                b = torch_path()
            else:
                b = torch_path()
                o = onnx_path()
            got.append((o, b))
    on = statistics.median(o for o, _ in got)
    tb = statistics.median(b for _, b in got)
    ratio = statistics.median(o / b for o, b in got)
    print(f"t={t:2d}: onnx {1e3 * on:.1f} ms, torch {1e3 * tb:.1f} ms, onnx/torch {ratio:.2f} [{pairs} pairs]",
          flush=True)  # fmt: skip
    return on, tb, ratio


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--pairs", type=int, default=15)
    a = ap.parse_args()
    pairs, ts = (3, (1,)) if a.quick else (max(9, a.pairs), (1, 20))

    import torch

    torch.set_num_threads(int(os.environ["KEYLOC_THREADS"]))
    tmp = Path(tempfile.mkdtemp(prefix="keyloc-bench-onnx-"))
    model, keypoints, image, camera = make_model(tmp, a.quick)

    rows = [(t, *measure(model, keypoints, image, camera, tmp / "onnx", t, pairs)) for t in ts]
    load = os.getloadavg()[0]
    what = "tiny test model" if a.quick else "default model"
    for t, on, tb, ratio in rows:
        emit(
            f"two-stage image -> pose, onnxruntime vs torch, t={t} ({what}, 640x480, 8 keypoints)",
            on,
            tb,
            "s",
            "onnx runtime no slower than torch in-process (ratio <= 1), without importing torch",
            ratio=ratio,
            notes=f"median of {pairs} interleaved pairs; ratio = median onnx/torch latency; one thread each; "
            f"load average {load:.1f}",
            baseline_name="TwoStage.predict + solve_pnp in-process (torch fp32)",
        )


if __name__ == "__main__":
    main()
