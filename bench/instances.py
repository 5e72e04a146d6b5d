"""Several instances in one image (issue 29): the cost of `Predictor.predict_instances` with K instances against
one `Predictor.predict` of the same image, through both services, measured in the same run, round by round.

Goal: with K instances, at most (1 + 0.8 K) times the single-instance time (one localiser pass finds them all;
each further instance is one keypoint pass on its own crop, one round trip and one PnP).

The model is the demo's default two-stage estimator, untrained, with min_score 0 (bench/_common.py
untrained_two_stage), its localiser's size head set to 30 px boxes: it then reports peaks everywhere, so
exactly K instances come back for any K (timing does not depend on the weights), on a 640x480 image, t = 1 and t = 20, one thread per process.

    python bench/instances.py            # K = 1, 2, 4; 10 rounds at t = 1, 4 at t = 20
    python bench/instances.py --quick    # K = 2, 3 rounds at t = 1
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import tempfile
import time
from pathlib import Path

from keyloc.render.gl import one_thread_env  # noqa: E402

one_thread_env()

from _common import emit, untrained_two_stage  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    import torch

    from clients.predictor import PredictConfig, Predictor
    from clients.services import services

    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="keyloc-bench-instances-"))
    model, keypoints, image, camera = untrained_two_stage()
    with torch.no_grad():  # untrained boxes are under a pixel (not instances): 30 localiser px (120 image px)
        model.loc.model.size.weight.zero_()
        model.loc.model.size.bias.fill_(math.log(30.0))
    path = model.save(tmp / "two_stage.pt")
    plan = ((1, 3, (2,)),) if a.quick else ((1, 10, (1, 2, 4)), (20, 4, (1, 2, 4)))
    rows = []
    with services() as (scene_ep, nn_ep):
        for t, rounds, ks in plan:
            with Predictor(scene_ep, nn_ep, path, keypoints, PredictConfig(mc=t, min_score=0.0)) as pred:
                pred.predict(image, camera)  # warm-up
                for k in ks:
                    multi, single = [], []
                    for _ in range(rounds):
                        t0 = time.perf_counter()
                        got = pred.predict_instances(image, camera, k)
                        multi.append(time.perf_counter() - t0)
                        assert got["n_instances"] == k, got["n_instances"]
                        t0 = time.perf_counter()
                        pred.predict(image, camera)
                        single.append(time.perf_counter() - t0)
                    rows.append((t, k, statistics.median(multi), statistics.median(single)))
                    print(
                        f"t={t:2d} K={k}: {1e3 * rows[-1][2]:.1f} ms against {1e3 * rows[-1][3]:.1f} ms single"
                    )
    load = os.getloadavg()[0]
    for t, k, m, s in rows:
        emit(
            f"predict_instances with {k} instance(s), two-stage estimator, t={t} (640x480, through both services)",
            round(m, 4),
            round(s, 4),
            "s",
            f"ratio <= {1 + 0.8 * k:.1f} (1 + 0.8 K)",
            round(m / s, 3),
            f"load average {load:.1f}; ratio = K instances / one predict of the same image",
            "one Predictor.predict",
        )


if __name__ == "__main__":
    main()
