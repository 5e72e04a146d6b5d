"""`keyloc train --pool POOL --out model.pt --minutes M [--validation DIR] [--resume | --overwrite]`: the two-stage
estimator trained in this process from a view pool (no service), both stages at once for the wall-clock budget
(nn_server/view_training.py TwoStageSession, the same loop the NN service runs). With --validation (a keyloc
dataset of full renders, e.g. `keyloc generate ... --split test`), the decoder, the refine pass and the covariance
calibration are chosen on it at the end (clients/two_stage_settings.py). --resume continues from --out: weights,
optimisers, steps and the training time already used (the learning-rate schedule follows it).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


class TrainPoolError(RuntimeError):
    """The pool training cannot run as asked."""


def model_for_pool(pool_dir: Path, two_stage: dict, seed: int):
    from keyloc.formats.pool import PoolError, read_manifest
    from keyloc.keypoints import KeypointFileError, from_json
    from nn_server.two_stage import ObjectGeometry, TwoStage, TwoStageConfig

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
    from nn_server.two_stage import TwoStage
    from nn_server.view_training import PoolViews, TwoStageSession

    if args.threads:
        torch.set_num_threads(args.threads)
    out, pool_dir = Path(args.out), Path(args.pool)
    if args.minutes is None:
        print("keyloc train: --pool trains for a wall-clock budget: give --minutes", file=sys.stderr)
        return 2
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
    last_save = time.monotonic()
    while session.running():
        time.sleep(1.0)
        st = session.status()
        if st["error"]:
            session.stop()
            print(f"keyloc train: {st['error']}", file=sys.stderr)
            return 2
        if time.monotonic() - last_save > args.save_every:
            session.save(out)
            last_save = time.monotonic()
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
