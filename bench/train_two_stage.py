"""The two-stage trainer's throughput: steps/s of the keypoint stage's StageLoop (its compositing thread feeding
the training thread, as on the NN service) against a bare PyTorch loop on the same network, optimiser and
batches, in the same run (goal >= 0.95); and its GFLOP/s against a dense matmul peak at the same thread count.

- keyloc: nn_server.two_stage.model.StageLoop over a pool on disk (composites made on the fly), the default CropNet,
  batch 16, 96x96 (the default crop), AdamW, one torch thread, fp32 channels_last (this CPU has no native bf16).
- baseline: the same Trainer's model and optimiser in a plain loop over 8 pre-made batches (no data work, no
  schedule, no clipping): forward, loss, backward, step.
- GFLOP/s: 3 x the forward FLOPs (torch.utils.flop_counter) x batch x steps/s; the peak is torch.mm of square
  matrices (up to 2048) in fp32 (and bf16) at one thread.
Rounds alternate; the figure is the median of the per-round ratios.
"""

from __future__ import annotations

import time

import numpy as np
from _common import bench_pool_and_model, emit, median_ratio, one_thread, quick_mode

from keyloc.render import gl

gl.import_pyrender()

import torch  # noqa: E402


def mm_gflops(dtype, max_n: int = 2048, min_s: float = 0.3) -> float:
    """GFLOP/s of torch.mm of n x n matrices, n doubled from 256 until one product takes min_s (or n = max_n):
    a CPU without native bf16 emulates it at ~1 GFLOP/s, where a fixed 2048 would take 15 s a product."""
    n = 256
    while True:
        a = torch.randn(n, n, dtype=dtype)
        b = torch.randn(n, n, dtype=dtype)
        torch.mm(a, b)
        t0 = time.perf_counter()
        torch.mm(a, b)
        dt = time.perf_counter() - t0
        if dt >= min_s or n >= max_n:
            break
        n *= 2
    reps = 3
    t0 = time.perf_counter()
    for _ in range(reps):
        torch.mm(a, b)
    return 2 * n**3 * reps / (time.perf_counter() - t0) / 1e9


def main() -> None:
    quick = quick_mode()
    one_thread()
    from torch.utils.flop_counter import FlopCounterMode

    from nn_server.two_stage import composite as CP
    from nn_server.two_stage.model import StageLoop

    rounds, seconds, n_views = (1, 3.0, 64) if quick else (5, 30.0, 256)
    lm, cfg, kp, views, model = bench_pool_and_model(n_views, "keyloc_bench_train_")
    tr = model.kp
    bd = CP.Backdrops(None)
    rng = np.random.default_rng(0)
    batches = [model.keypoint_batch([views.get(int(i)) for i in rng.integers(0, len(views), 16)], rng, bd)
               for _ in range(8)]  # fmt: skip
    with FlopCounterMode(display=False) as fc:
        tr.model(batches[0]["x"][:1])
    gflop_fwd = fc.get_total_flops() / 1e9

    def bare_rate() -> float:
        tr.model.train()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            b = batches[n % len(batches)]
            loss = tr.loss(tr.model(b["x"]), b)
            tr.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            tr.optimizer.step()
            n += 1
        return n / (time.perf_counter() - t0)

    def make(rng_):
        return model.keypoint_batch([views.get(int(i)) for i in rng_.integers(0, len(views), 16)], rng_, bd)

    def loop_rate() -> tuple[float, float]:
        loop = StageLoop("keypoints", tr, make, seconds)
        loop.start()
        loop.join()
        st = loop.status()
        return st["steps_this_session"] / st["elapsed_s"], st["data_wait_fraction"]

    def lanes_rate(lanes: int) -> float:
        """Samples/s of Trainer.step_lanes with `lanes` pre-made batches per step (no data work)."""
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / 2:
            tr.step_lanes([batches[(n + i) % len(batches)] for i in range(lanes)])
            n += lanes
        return 16 * n / (time.perf_counter() - t0)

    bare_rate()  # warm-up
    pairs, waits, lane_pairs = [], [], []
    for _ in range(rounds):
        k, w = loop_rate()
        pairs.append((k, bare_rate()))
        waits.append(w)
        lane_pairs.append((lanes_rate(2), lanes_rate(1)))
    k_rate = float(np.median([p[0] for p in pairs]))
    gflops = 3 * gflop_fwd * 16 * k_rate
    min_s = 0.05 if quick else 0.3
    peak32, peak16 = mm_gflops(torch.float32, min_s=min_s), mm_gflops(torch.bfloat16, min_s=min_s)
    emit(
        "two-stage trainer (keypoint StageLoop with compositing thread) vs bare PyTorch loop",
        round(k_rate, 3),
        round(float(np.median([p[1] for p in pairs])), 3),
        "steps/s",
        ">= 0.95",
        round(median_ratio(pairs), 3),
        f"CropNet {gflop_fwd:.3f} GFLOP/img fwd, batch 16, 1 thread, fp32 channels_last; {gflops:.1f} GFLOP/s = "
        f"{gflops / peak32:.2f} of fp32 torch.mm ({peak32:.0f} GFLOP/s), {gflops / peak16:.2f} of bf16 torch.mm "
        f"({peak16:.0f} GFLOP/s); data wait {100 * float(np.median(waits)):.1f} %",
        "bare loop, pre-made batches",
    )
    emit(
        "keypoint stage with two lanes (Trainer.step_lanes: a batch per thread and core) vs one",
        round(float(np.median([p[0] for p in lane_pairs])), 1),
        round(float(np.median([p[1] for p in lane_pairs])), 1),
        "samples/s",
        ">= 1.5 on 2 idle cores",
        round(median_ratio(lane_pairs), 3),
        "CropNet batch 16 per lane, pre-made batches, 1 torch thread per lane; the demo's keypoint stage takes the "
        "localiser's core this way once the localiser's budget is used",
        "one lane (Trainer.step)",
    )


if __name__ == "__main__":
    main()
