"""`keyloc train --dataset DIR --out model.ckpt [--steps S | --minutes M] [--resume | --overwrite]`: offline training.
`keyloc train --pool POOL --out model.pt --minutes M [--validation DIR]`: the two-stage estimator (train_pool.py).

In-process (no service needed). Writes the checkpoint (--out, atomically, every --ckpt-every steps and at the
end), a CSV log (<out>.csv) and a loss/PCK curve (<out>.png). --resume continues from --out: weights, optimizer,
step and every RNG come back, and the batches are a function of the step, so in deterministic mode the losses
continue exactly as if the run had not stopped. An existing --out is never replaced silently: without --resume
the command refuses it unless --overwrite is given. Under torchrun it trains with DDP (nn_server/distributed.py).

Errors (a missing dataset, an unreadable checkpoint, a keypoint set that is not the dataset's) are one line on
stderr and exit code 2. Flags that cannot work are refused so before anything starts, in argparse's wording
("argument --FLAG: ..."): a --minutes that is not a positive number, a --steps below 1, --validation without
--pool, and the --pool inputs of train_pool.check_pool_inputs (a --validation set of another mesh, units or
keypoint set than the pool's, or no keyloc dataset with a test split; a --keypoints that is not the pool's set).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="train a keypoint network offline on a keyloc/BOP dataset",
        description="Train a keypoint network offline on a keyloc/BOP dataset. It refuses to replace an "
        "existing --out unless --resume (continue it) or --overwrite (start again) is given.",
    )
    _add_args(p)
    p.set_defaults(func=run)


def _add_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--dataset", help="keyloc or BOP dataset folder (a single network)")
    g.add_argument(
        "--pool", help="a view pool (keyloc pool): trains the two-stage estimator, needs --minutes"
    )
    p.add_argument(
        "--validation", default=None, help="--pool: a keyloc dataset to choose settings and calibrate on"
    )
    p.add_argument("--two-stage", default=None, help="--pool: JSON file with TwoStageConfig fields")
    p.add_argument(
        "--backgrounds", default=None, help="--pool: a folder of background photos for the composites"
    )
    p.add_argument("--save-every", type=float, default=120.0, help="--pool: seconds between checkpoints")
    p.add_argument(
        "--progress-every",
        type=float,
        default=15.0,
        help="--pool: seconds between progress lines on stderr (steps, steps/s, loss, time left; 0 = none)",
    )
    p.add_argument("--out", required=True, help="checkpoint to write (keyloc.ckpt format)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--steps", type=int, help="train until this global step (default 1000)")
    g.add_argument("--minutes", type=float, help="train for this many minutes")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue from --out if it exists")
    g.add_argument(
        "--overwrite",
        action="store_true",
        help="start a new run even if --out exists, replacing it (without --resume or --overwrite, train "
        "refuses to replace an existing --out)",
    )
    p.add_argument("--split", default=None, help="dataset split folder (default: the only one)")
    p.add_argument("--obj-id", type=int, default=None)
    p.add_argument(
        "--keypoints",
        default=None,
        help="keypoint set file (default DIR/keypoints/obj_%%06d.json); it must be the set the dataset was "
        "made with (same sha256 as DIR/keypoints and manifest.json); with --pool, if given, the pool's set",
    )
    p.add_argument("--model", default="hourglass", help="hourglass | filtering | resnet_reg | roked | dream")
    p.add_argument("--model-config", default="{}", help="JSON overrides of the model config")
    p.add_argument("--input", default="256x256", help="network input HxW")
    p.add_argument("--mode", default="full", choices=("full", "crop"))
    p.add_argument("--crop-pad", type=float, default=0.15)
    p.add_argument("--normalize", action="store_true", help="ImageNet mean/std input normalisation")
    p.add_argument("--sigma-px", type=float, default=None, help="heatmap Gaussian sigma in input px")
    p.add_argument(
        "--train-config", default="{}", help="JSON overrides of TrainConfig (nn_server/trainer.py)"
    )
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=2.5e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--deterministic", action="store_true", help="bit-reproducible CPU training")
    p.add_argument("--bf16", default="auto", choices=("auto", "on", "off"))
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--val-every", type=int, default=200)
    p.add_argument("--ckpt-every", type=int, default=100)
    p.add_argument(
        "--calibrate-mc",
        type=int,
        default=20,
        help="MC-dropout passes for the covariance calibration on the validation split at the end (0 = skip)",
    )
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")


class TrainError(Exception):
    """A run that cannot start as asked; the message is the one line the command prints."""


def run(args: argparse.Namespace) -> int:
    from nn_server.checkpoint import CheckpointError

    try:
        return _run(args)
    except (TrainError, CheckpointError, ValueError, OSError) as e:
        # ValueError covers DatasetError (bop_reader) and KeypointSetMismatch (nn_server/dataset.py)
        print(f"keyloc train: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    out = _checked_out(args)
    _check_flags(args)
    from protocol.threads import configure_threads

    configure_threads(use_torch=False)  # KEYLOC_THREADS, before torch is imported (--threads overrides)
    if args.pool:
        from keyloc.render import gl

        gl.preload_torch_compiler()
        from .train_pool import run_pool

        return run_pool(args)
    import torch

    from nn_server import distributed as D
    from nn_server.dataset import DatasetSamples, index_dataset
    from nn_server.trainer import TrainLog

    if args.threads:
        torch.set_num_threads(args.threads)
    refs, kset, obj_id = index_dataset(args.dataset, args.split, args.obj_id, args.keypoints)
    info = D.init_distributed()
    train_refs, val_refs = _split_validation(refs, args.val_fraction, args.seed)
    train_set, val_set = DatasetSamples(train_refs), DatasetSamples(val_refs)
    trainer, resumed_from = _make_trainer(args, out, train_refs, kset)
    D.wrap_ddp(trainer, info)
    bs = trainer.train_cfg.batch_size
    sharder = D.StepSharder(len(train_set), bs, info, seed=trainer.train_cfg.seed)
    log = TrainLog(out.with_suffix(".csv"), resume_step=resumed_from) if info.is_main else None
    target = args.steps if args.steps else (None if args.minutes else 1000)
    deadline = time.monotonic() + 60 * args.minutes if args.minutes else None
    if info.is_main:
        print(
            f"train: {len(train_set)} train / {len(val_set)} val samples of object {obj_id}, "
            f"model {trainer.model_cfg.name} ({'pretrained' if getattr(trainer.model_cfg, 'pretrained', False) else 'random init'}), "
            f"device {trainer.device}, bf16 {trainer.bf16}, world {info.world_size}, from step {trainer.step_count}",
            flush=True,
        )
    _train_steps(args, trainer, sharder, train_set, val_set, log, info, out, target, deadline)
    if info.is_main:
        _finish(args, trainer, val_set, log, out)
    D.cleanup(info)
    return 0


def _checked_out(args: argparse.Namespace) -> Path:
    """--out, refused (TrainError) when it exists without --resume or --overwrite, or is a folder."""
    out = Path(args.out)
    if out.exists() and not (args.resume or args.overwrite):
        raise TrainError(
            f"{out} exists: pass --resume to continue that run or --overwrite to replace it with a new one"
        )
    if out.is_dir():
        raise TrainError(f"--out {out} is a folder; give the checkpoint file to write")
    return out


def _check_flags(args: argparse.Namespace) -> None:
    """Refuse (TrainError, "argument --FLAG: ...") the flags that cannot work, before anything starts."""
    if args.minutes is not None and not (math.isfinite(args.minutes) and args.minutes > 0):
        raise TrainError(f"argument --minutes: must be a positive number of minutes, not {args.minutes:g}")
    if args.steps is not None and args.steps < 1:
        raise TrainError(f"argument --steps: must be at least 1, not {args.steps}")
    if args.progress_every < 0:
        raise TrainError(
            f"argument --progress-every: must be 0 (none) or more seconds, not {args.progress_every:g}"
        )
    if args.pool:
        from .train_pool import check_pool_inputs

        check_pool_inputs(args)  # raises PoolInputError (a ValueError)
    elif args.validation:
        raise TrainError(
            "argument --validation: only with --pool (--dataset validates on --val-fraction of its frames)"
        )


def _split_validation(refs: list, val_fraction: float, seed: int) -> tuple[list, list]:
    """(train, validation) refs. The validation split is a fixed, seed-determined subset, the same on every
    rank and after a resume; none for fewer than 10 frames."""
    import numpy as np

    order = np.random.default_rng(12345 + seed).permutation(len(refs))
    n_val = int(round(val_fraction * len(refs))) if len(refs) >= 10 else 0
    val_refs = [refs[i] for i in sorted(order[:n_val])]
    train_refs = [refs[i] for i in sorted(order[n_val:])]
    return train_refs, val_refs


def _make_trainer(args: argparse.Namespace, out: Path, train_refs: list, kset):
    """The Trainer: the checkpoint at out with --resume (returns its step as resumed_from), else a new one
    from the command's model, input and train settings (resumed_from None)."""
    from nn_server.heatmaps import HeatmapSpec
    from nn_server.trainer import InputConfig, TrainConfig, Trainer

    if args.resume and out.exists():
        trainer = Trainer.from_checkpoint(out)
        return trainer, trainer.step_count
    h, w = (int(v) for v in args.input.lower().split("x"))
    mc = {"name": args.model, "num_keypoints": len(train_refs[0].uv), **json.loads(args.model_config)}
    tc = {
        "batch_size": args.batch,
        "lr": args.lr,
        "seed": args.seed,
        "augment": not args.no_augment,
        "deterministic": args.deterministic,
        "bf16": args.bf16,
        **json.loads(args.train_config),
    }
    if args.steps:
        tc.setdefault("total_steps", args.steps)
    inp = InputConfig(h, w, args.mode, args.crop_pad, args.normalize)
    spec = None
    if args.sigma_px:
        from nn_server.nets.common import build_model

        spec = HeatmapSpec(build_model(mc).stride, args.sigma_px)
    trainer = Trainer(
        mc,
        inp,
        spec,
        TrainConfig.from_dict(tc),
        kset.sha256 if kset else "",
        kset.names if kset else None,
    )
    return trainer, None


def _train_steps(
    args: argparse.Namespace, trainer, sharder, train_set, val_set, log, info, out: Path, target, deadline
) -> None:
    """Train until step `target` or the monotonic `deadline`: one log row a step, validation every
    --val-every steps and a checkpoint every --ckpt-every (on the main rank)."""
    from nn_server import distributed as D

    t0 = time.perf_counter()
    while True:
        if target is not None and trainer.step_count >= target:
            break
        if deadline is not None and time.monotonic() >= deadline:
            break
        idx = sharder.indices(trainer.step_count)
        r = trainer.train_on([train_set[i] for i in idx])
        step = r["step"]
        loss = D.all_reduce_mean(r["loss"], info)
        row = {
            "step": step,
            "loss": repr(loss),
            "lr": r["lr"],
            "elapsed_s": round(time.perf_counter() - t0, 3),
        }
        if val_set and args.val_every and step % args.val_every == 0 and info.is_main:
            v = trainer.evaluate(list(val_set))
            trainer.metrics = {"step": step, **v}
            row.update(val_pck2=v["pck@2px"], val_pck5=v["pck@5px"], val_mean_err_px=v["mean_err_px"])
            print(f"step {step}: loss {loss:.4g}, val PCK@2px {v['pck@2px']:.3f}", flush=True)
        if log is not None:
            log.write(row)
        if info.is_main and args.ckpt_every and step % args.ckpt_every == 0:
            trainer.save(out)


def _finish(args: argparse.Namespace, trainer, val_set, log, out: Path) -> None:
    """The main rank's end of a run: calibrate the covariances, save the checkpoint, plot the log."""
    if val_set and args.calibrate_mc > 0:
        # covariance calibration on the held-out split (nn_server/uncertainty/calibration.py): one scale per
        # method so that coverage at s = 1 is the ideal 2-D 0.393; predict applies it by default
        from nn_server.uncertainty.calibration import calibrate_trainer

        cal = calibrate_trainer(trainer, list(val_set), t=args.calibrate_mc)
        print(
            f"calibrated covariances on {len(val_set)} held-out frames: {cal.to_dict()['scales']}",
            flush=True,
        )
    trainer.save(out)
    png = log.plot(out.with_suffix(".png"))
    print(f"wrote {out} (step {trainer.step_count}), {log.path}, {png}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="keyloc train")
    _add_args(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
