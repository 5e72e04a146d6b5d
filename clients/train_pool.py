"""`keyloc train --pool POOL --out model.pt --minutes M [--validation DIR] [--resume | --overwrite]`: the two-stage
estimator trained in this process from a view pool (no service), both stages at once for the wall-clock budget
(nn_server/two_stage/session.py TwoStageSession, the same loop the NN service runs). With --validation (a keyloc
dataset of full renders, e.g. `keyloc generate ... --split test`), the decoder, the refine pass and the covariance
calibration are chosen on it at the end (clients/two_stage_settings.py). --resume continues from --out: weights,
optimisers, steps and the training time already used (the learning-rate schedule follows it).

Before anything starts (check_pool_inputs, called by clients/cmd_train.py) the command refuses, in one line that
names the flag (exit code 2): no --minutes; a --pool that is no readable pool; a --keypoints that is not the
pool's own set; a --validation that is missing, no keyloc dataset, has no finished frames in a "test" split, or
was made with another mesh, units or keypoint set than the pool (its covariance calibration would be fitted to
another set's keypoints). While it trains it prints a progress line on stderr every --progress-every seconds:
each stage's steps, steps/s and loss, and the training time left.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

# what a validation set must share with the pool: the keys of both manifests' "identity"
VALIDATION_IDENTITY = ("mesh_sha256", "units", "keypoints_sha256")


class TrainPoolError(RuntimeError):
    """The pool training cannot run as asked."""


class PoolInputError(ValueError):
    """A flag of `keyloc train --pool` refused before anything starts; the message is "argument --FLAG: ..."."""


def check_pool_inputs(args) -> None:
    """Refuse (PoolInputError, one line naming the flag) what would otherwise be found only after the whole
    budget, or never (module doc). Reads manifests and keypoint files only: no torch, no training."""
    from keyloc.formats.pool import PoolError, read_manifest

    if args.minutes is None:
        raise PoolInputError("argument --minutes: --pool trains for a wall-clock budget; give --minutes")
    pool_dir = Path(args.pool)
    try:
        pool = read_manifest(pool_dir)
    except PoolError as e:
        raise PoolInputError(f"argument --pool: {e}") from None
    ident = pool.get("identity") or {}
    if args.keypoints:
        _check_keypoints(Path(args.keypoints), pool_dir, ident)
    if args.validation:
        _check_validation(Path(args.validation), pool_dir, ident)


def _check_keypoints(path: Path, pool_dir: Path, ident: dict) -> None:
    """--keypoints with --pool: accepted only when it is the set the pool was made with."""
    from keyloc.keypoints import KeypointFileError, load_keypoints

    try:
        sha = load_keypoints(path).sha256
    except KeypointFileError as e:
        raise PoolInputError(f"argument --keypoints: {e}") from None
    if sha != ident.get("keypoints_sha256"):
        raise PoolInputError(
            f"argument --keypoints: {path} is keypoint set {sha}, but the pool {pool_dir} was made with set "
            f"{ident.get('keypoints_sha256')} ({pool_dir / 'keypoints.json'}); with --pool leave --keypoints out"
        )


def _check_validation(path: Path, pool_dir: Path, ident: dict) -> None:
    """--validation: a keyloc dataset with finished frames in its "test" split, made with the pool's mesh, units
    and keypoint set (VALIDATION_IDENTITY)."""
    from keyloc.control.generate import KEYLOC_DATASET_FORMAT
    from keyloc.formats.bop_reader import Dataset, DatasetError

    flag = "argument --validation"
    make = "make one with keyloc generate --split test from the pool's mesh and keypoint set"
    if not path.is_dir():
        raise PoolInputError(f"{flag}: {path}: {'not a folder' if path.exists() else 'no such folder'}")
    if not (path / "manifest.json").is_file():
        raise PoolInputError(f"{flag}: {path} is not a keyloc dataset (no manifest.json); {make}")
    try:
        manifest = json.loads((path / "manifest.json").read_text())
    except (OSError, ValueError) as e:
        raise PoolInputError(f"{flag}: {path / 'manifest.json'}: cannot read it ({e})") from None
    fmt = manifest.get("format") if isinstance(manifest, dict) else None
    if fmt != KEYLOC_DATASET_FORMAT:
        raise PoolInputError(
            f"{flag}: {path} is not a keyloc dataset (its manifest.json format is {fmt!r}, not "
            f"{KEYLOC_DATASET_FORMAT!r}); {make}"
        )
    if not (path / "test").is_dir():
        raise PoolInputError(f"{flag}: {path} has no test split ({path / 'test'}); {make}")
    try:
        n = len(Dataset(path, "test").frames())
    except DatasetError as e:
        raise PoolInputError(f"{flag}: {e}") from None
    if n == 0:
        raise PoolInputError(f"{flag}: {path} has no finished frames in its test split; {make}")
    theirs = manifest.get("identity") or {}
    for field in VALIDATION_IDENTITY:
        if theirs.get(field) != ident.get(field):
            raise PoolInputError(
                f"{flag}: {path} was made with {field} {theirs.get(field)}, but the pool {pool_dir} with "
                f"{ident.get(field)}; make the validation set from the pool's mesh, units and keypoint set"
            )


def progress_line(status: dict) -> str:
    """One line of a TwoStageSession status: each stage's steps, steps/s and loss, and the training time left
    (the longest stage's budget less its training time; the localiser has the shorter budget)."""
    parts, left = [], 0.0
    for name, s in status["stages"].items():
        part = f"{name} {s['step']} steps"
        rate = s.get("steps_per_s")
        part += f", {rate:.2f} steps/s" if rate else ", - steps/s"
        loss = s.get("loss_ema") if s.get("loss_ema") is not None else s.get("loss")
        if isinstance(loss, (int, float)) and math.isfinite(loss):
            part += f", loss {loss:.3g}"
        stage_left = float(s["budget_s"]) - float(s["elapsed_s"])
        if stage_left <= 0:
            part += " (done)"
        parts.append(part)
        left = max(left, stage_left)
    when = f"{left / 60:.1f} min" if left >= 90 else f"{left:.0f} s"
    return f"train: {' | '.join(parts)} | {when} left"


def watch(
    session, out, save_every: float, progress_every: float, log=None, poll_s: float = 1.0
) -> str | None:
    """Wait while `session` trains: a checkpoint every `save_every` s, a progress_line every `progress_every` s
    (0: none) through `log` (default: stderr). Returns a stage's error, or None when the budget is used."""
    if log is None:

        def log(line: str) -> None:
            print(line, file=sys.stderr, flush=True)

    last_save = last_print = time.monotonic()
    while session.running():
        time.sleep(poll_s)
        st = session.status()
        if st["error"]:
            return st["error"]
        now = time.monotonic()
        if now - last_save > save_every:
            session.save(out)
            last_save = now
        if progress_every and now - last_print >= progress_every:
            log(progress_line(st))
            last_print = now
    return None


def model_for_pool(pool_dir: Path, two_stage: dict, seed: int):
    from keyloc.formats.pool import PoolError, read_manifest
    from keyloc.keypoints import KeypointFileError, from_json
    from nn_server.two_stage.model import ObjectGeometry, TwoStage, TwoStageConfig

    try:
        m = read_manifest(pool_dir)
        ks = from_json(json.loads((pool_dir / "keypoints.json").read_text()))
    except (PoolError, KeypointFileError, OSError, ValueError) as e:
        raise TrainPoolError(f"--pool {pool_dir}: {e}") from None
    o = m["object"]
    if "hull_m" not in o:
        raise TrainPoolError(f"--pool {pool_dir}: the manifest has no object hull (made by an older keyloc)")
    geo = ObjectGeometry(
        float(o["diameter_m"]), o["sphere_centre_m"], float(o["sphere_radius_m"]), o["hull_m"]
    )
    try:
        return TwoStage(TwoStageConfig.from_dict(two_stage), ks.names, ks.sha256, ks.xyz, geo, seed=seed)
    except (ValueError, TypeError) as e:
        raise TrainPoolError(f"--two-stage: {e}") from None


def run_pool(args) -> int:
    import torch

    from keyloc.formats.pool import PoolError
    from nn_server import checkpoint as C
    from nn_server.two_stage.model import TwoStage
    from nn_server.two_stage.session import PoolViews, TwoStageSession

    if args.threads:
        torch.set_num_threads(args.threads)
    out, pool_dir = Path(args.out), Path(args.pool)  # the flags were checked: check_pool_inputs
    try:
        two_stage = json.loads(Path(args.two_stage).read_text()) if args.two_stage else {}
        if out.exists() and args.resume:
            model = TwoStage.from_checkpoint(out)
        else:
            model = model_for_pool(pool_dir, two_stage, args.seed)
        views = PoolViews(str(pool_dir), keypoints_sha256=model.keypoints_sha256)
    except (TrainPoolError, PoolError, C.CheckpointError, OSError, ValueError) as e:
        print(f"keyloc train: {e}", file=sys.stderr)
        return 2
    # a killed run resumes to the budget it had (same schedule); a finished one is extended by --minutes
    used = max(model.elapsed_s.values()) if model.elapsed_s else 0.0
    if args.resume and model.budget_s and used < model.budget_s:
        budget = float(model.budget_s)
    else:
        budget = 60.0 * args.minutes + (used if args.resume else 0.0)
    import os

    session = TwoStageSession(
        model, views, budget, backgrounds=args.backgrounds, threads_after=args.threads or os.cpu_count()
    )
    print(
        f"train: two-stage on {len(views)} pool views ({views.stats()['bytes'] / 1e6:.0f} MB), "
        f"{args.minutes:g} min, from steps {model.kp.step_count}/{model.loc.step_count}",
        flush=True,
    )
    session.start()
    error = watch(session, out, args.save_every, args.progress_every)
    if error:
        session.stop()
        print(f"keyloc train: {error}", file=sys.stderr)
        return 2
    session.stop()
    st = session.status()
    session.save(out)
    if args.validation:
        from keyloc.mesh import load_mesh

        from .two_stage_settings import choose_and_calibrate, dataset_records

        mesh = load_mesh(views.pool.manifest["object"]["mesh_path"], views.pool.manifest["identity"]["units"])

        def predict(decoder: str, refine: bool, t: int):
            def estimate(image, K, size):
                return estimate_in_process(model, image, K, t, decoder, refine)

            return dataset_records(args.validation, estimate)

        print(
            f"validation: choosing the decoder and refine pass and calibrating on {args.validation}",
            flush=True,
        )
        chosen = choose_and_calibrate(predict, 20, mesh.mesh.vertices, mesh.diameter, print)
        model.kp.calibration = chosen["calibration"]
        import dataclasses

        model.config = dataclasses.replace(model.config, decoder=chosen["decoder"], refine=chosen["refine"])
        session.save(out)
    for name, s in st["stages"].items():
        print(
            f"{name}: {s['step']} steps, {s['steps_per_s'] or 0:.2f} steps/s, data wait {s['data_wait_fraction']:.1%}"
        )
    print(f"wrote {out}")
    return 0


def estimate_in_process(model, image, K, t: int, decoder: str, refine: bool) -> dict:
    """The Predictor.estimate dict of one image, in this process: TwoStage.predict and solve_pnp in
    keyloc.convert.estimate's flow, with the two-stage PnP, minimum score and the unfitted pose confidence."""
    import numpy as np

    from keyloc.convert import estimate as E

    def keypoints(box):
        r = model.predict(image, box, t=t, decoder=decoder)
        if r["found"]:
            # the scale the model applied, where the predict reply of the service states it
            r["covariance"] = {"scale": np.asarray(r["cov_scale"], np.float64).tolist()}
        return r

    xyz = np.asarray(model.keypoints_xyz, np.float64)
    config = E.EstimateConfig(E.two_stage_spec(), E.TWO_STAGE_MIN_SCORE, refine, model.geometry.hull_m)
    return E.estimate(keypoints, E.solve_in_process(xyz, K), xyz, K, (image.shape[1], image.shape[0]), config)
