"""Trainer overhead and bf16 accuracy (nn_server/trainer.py).

1. steps/s of Trainer.step against a bare PyTorch loop of the same model (same init, Adam, the same MSE heatmap
   loss, the same channels_last/bf16 settings, the same pre-built batch), measured in the same run, interleaved.
   Goal: trainer / bare >= 0.95. Also the achieved GFLOP/s (torch.utils.flop_counter, forward + backward).
   Data preparation (warp + augmentation + prior rendering) is timed separately: it is not part of the step.
2. fp32 vs bf16 inference of one fp32-trained model on >= 1000 keypoints: the fraction within 0.5 px, and both
   against ground truth. Frames are procedural (tests/nn_synth.py), not rendered.

    python bench/train.py [--quick] [--features 256 --size 256 --batch 8]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from nn_synth import synth_frames  # noqa: E402

from nn_server import heatmaps as hm  # noqa: E402
from nn_server.heatmaps import HeatmapSpec  # noqa: E402
from nn_server.nets.common import build_model  # noqa: E402
from nn_server.trainer import InputConfig, TrainConfig, Trainer  # noqa: E402


def bare_loop(cfg: dict, trainer: Trainer, batch: dict):
    """The same model, optimizer and loss as the trainer, written as the plainest PyTorch loop."""
    torch.manual_seed(trainer.train_cfg.seed)
    model = build_model(cfg)
    model.load_state_dict(trainer.model.state_dict())
    model.to(trainer.device)
    if trainer.channels_last:
        model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=trainer.train_cfg.lr)
    s = trainer.heatmap.stride
    h, w = trainer.input_hw
    target = hm.render_gaussians_torch(
        batch["uv"], batch["valid"], (h // s, w // s), s, trainer.heatmap.sigma_px
    )
    x = batch["x"]

    def step() -> float:
        model.train()
        with torch.autocast(trainer.device.type, dtype=torch.bfloat16, enabled=trainer.bf16):
            out = model(x)
        loss = sum(((hmap.float() - target) ** 2).mean() for hmap in out["heatmaps"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), trainer.train_cfg.grad_clip)
        opt.step()
        return float(loss.detach())

    return model, step


def flops_per_step(model: torch.nn.Module, x: torch.Tensor) -> int:
    with FlopCounterMode(display=False) as fc:
        out = model(x)
        sum(h.float().sum() for h in out["heatmaps"]).backward()
    model.zero_grad(set_to_none=True)
    return fc.get_total_flops()


def bench_steps(args) -> dict:
    cfg = {"name": "hourglass", "num_keypoints": 4, "features": args.features}
    size = args.size
    t = Trainer(
        cfg,
        InputConfig(size, size),
        HeatmapSpec(4, 2.0 * 4),
        TrainConfig(augment=True, batch_size=args.batch, bf16=args.bf16, channels_last=args.channels_last),
    )
    frames = synth_frames(args.batch, seed=0, hw=(size, size))
    t0 = time.perf_counter()
    batch = t.make_batch(frames, train=True)
    prep_s = time.perf_counter() - t0
    _, bare_step = bare_loop(cfg, t, batch)
    for _ in range(args.warmup):
        t.step(batch)
        bare_step()
    tt, tb = [], []
    for _ in range(args.steps):  # interleaved, so that machine load hits both alike
        a = time.perf_counter()
        t.step(batch)
        tt.append(time.perf_counter() - a)
        a = time.perf_counter()
        bare_step()
        tb.append(time.perf_counter() - a)
    fl = flops_per_step(build_model(cfg), batch["x"].float().contiguous())
    mt, mb = float(np.median(tt)), float(np.median(tb))
    return {
        "model": f"hourglass f{args.features}",
        "input": f"{size}x{size}",
        "batch": args.batch,
        "bf16": t.bf16,
        "channels_last": t.channels_last,
        "threads": torch.get_num_threads(),
        "trainer_step_s": mt,
        "bare_step_s": mb,
        "ratio_steps_per_s": mb / mt,
        "gflop_per_step": fl / 1e9,
        "trainer_gflops": fl / 1e9 / mt,
        "prep_s_per_batch": prep_s,
    }


def bench_bf16(args) -> dict:
    frames = synth_frames(20, seed=0)
    t = Trainer(
        {"name": "hourglass", "num_keypoints": 4, "features": 32},
        InputConfig(64, 64),
        HeatmapSpec(4, 6.0),
        TrainConfig(augment=False, lr=2e-3, bf16="off", schedule="cosine", total_steps=args.train_steps),
    )
    rng = np.random.default_rng(0)
    for _ in range(args.train_steps):
        t.train_on([frames[j] for j in rng.choice(20, 8, replace=False)])
    test = frames + synth_frames(args.eval_frames - 20, seed=9)
    d, e32, e16 = [], [], []
    for s in test:
        a = t.predict_arrays(s.image, bf16=False)["uv"]
        b = t.predict_arrays(s.image, bf16=True)["uv"]
        d.append(np.linalg.norm(a - b, axis=1))
        e32.append(np.linalg.norm(a - s.uv, axis=1))
        e16.append(np.linalg.norm(b - s.uv, axis=1))
    d, e32, e16 = (np.concatenate(v) for v in (d, e32, e16))
    return {
        "keypoints": int(d.size),
        "within_0.5px": float((d <= 0.5).mean()),
        "median_diff_px": float(np.median(d)),
        "p95_diff_px": float(np.percentile(d, 95)),
        "fp32_median_err_px": float(np.median(e32)),
        "bf16_median_err_px": float(np.median(e16)),
        "train_steps": args.train_steps,
        "note": "procedural frames; 20 training frames + unseen ones",
    }


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--features", type=int, default=256)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--bf16", default="auto", choices=("auto", "on", "off"))
    p.add_argument("--channels-last", default="auto", choices=("auto", "on", "off"))
    p.add_argument("--skip-accuracy", action="store_true", help="only the steps/s part")
    p.add_argument("--train-steps", type=int, default=250)
    p.add_argument("--eval-frames", type=int, default=250)
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.quick:
        args.features, args.size, args.batch, args.steps, args.warmup = 32, 64, 4, 5, 1
        args.train_steps, args.eval_frames = 20, 25
    steps = bench_steps(args)
    print(json.dumps({"steps": steps}))
    print(
        f"trainer/bare steps/s ratio: {steps['ratio_steps_per_s']:.3f} (goal >= 0.95); "
        f"{steps['trainer_gflops']:.1f} GFLOP/s achieved"
    )
    from _common import emit

    emit(
        f"train steps/s (hourglass {args.features} ch, {args.size}px, batch {args.batch})",
        1.0 / steps["trainer_step_s"],
        1.0 / steps["bare_step_s"],
        "steps/s",
        ">= 0.95",
        ratio=steps["ratio_steps_per_s"],
        notes=f"{steps['trainer_gflops']:.1f} GFLOP/s achieved",
        baseline_name="bare PyTorch loop, same model",
    )
    if args.skip_accuracy:
        return 0
    acc = bench_bf16(args)
    print(json.dumps({"bf16": acc}))
    print(f"bf16 vs fp32: {100 * acc['within_0.5px']:.1f}% of {acc['keypoints']} keypoints within 0.5 px")
    emit(
        "bf16 inference of an fp32 model: keypoints within 0.5 px of fp32",
        acc["within_0.5px"],
        1.0,
        "fraction",
        ">= 0.95",
        notes=f"{acc['keypoints']} keypoints",
        baseline_name="fp32 (all)",
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
