"""keyloc demo [--minutes M] [--out DIR] [--scene EP [EP ...] --nn EP]

The main job end to end on the bundled default object (keyloc/assets.py), from nothing but its CAD model and a
camera, with the two-stage estimator (docs/guide/demo.md):

1. services: an NN service and one scene service per core, on loopback (or --scene/--nn);
2. Generate (scene service: load_mesh, seed): the trained keypoint set by farthest-point sampling, and a surf set
   (the determinant-of-Hessian detector where OpenCV lacks SURF) drawn beside it for display;
3. Control: the scene services render the view pool (render_pool; render once, composite many), then a
   held-out set (occluders in 60 % of the frames) and a validation set, with other seeds;
4. the NN service trains the localiser and the crop keypoint network in parallel from the pool for --minutes
   (train_start; each stage on its own core, the learning rate following the wall clock);
5. on the validation set (never the held-out one): the keypoint decoder and the refine pass are chosen and the
   covariance scale is calibrated, then stored in the checkpoint;
6. Convert: `keyloc evaluate` on the held-out set (localiser -> crop -> MC dropout -> RANSAC + LM PnP; no ground
   truth), every metric of the scoring library;
7. DIR (default runs/demo-<UTC time>/): report.md, metrics.json, plots, an overlay contact sheet, the model.

Thread counts are set for a shared machine (KEYLOC_THREADS=1: torch, OpenMP and llvmpipe one thread each).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

from clients import args as cli

# Network presets: the default is sized for a 2-core CPU and a few minutes of training; tiny is for tests.
NETS = {
    "default": {"pool": 3600, "two_stage": {}},
    "tiny": {
        "pool": 640,
        "two_stage": {
            "crop_size": 64,
            "localizer_hw": [60, 80],
            "keypoint_model": {"name": "cropnet", "stem": 16, "widths": [16, 32, 48], "decoder": 24},
            "localizer_model": {"name": "centernet", "stem": 8, "widths": [12, 24, 32], "decoder": 16},
            # a minute is too short to hand the localiser's core over: both stages train throughout
            "localizer_budget_fraction": 1.0,
        },
    },
}
GOALS = {"pck5_visible": 0.95, "add_0.1d": 0.9, "minutes_total": 10.0}


def add_parser(subparsers) -> None:
    summary = "the main job end to end on the bundled object: seed, pool, train both stages, evaluate, report"
    p = cli.add_command(subparsers, "demo", summary, __doc__)
    p.add_argument("--minutes", type=float, default=7.5, help="training budget in minutes (default 7.5)")
    p.add_argument("--out", default=None, help="output folder (default runs/demo-<UTC time>/)")
    p.add_argument("--net", choices=sorted(NETS), default="default", help="network preset (default: default)")
    p.add_argument("-n", "--n-keypoints", dest="keypoints", type=int, default=10, help="keypoints to seed")
    p.add_argument("--pool", type=int, default=None, help="views in the pool (default: the preset's)")
    p.add_argument("--heldout", type=int, default=200, help="held-out frames (default 200)")
    p.add_argument("--validation", type=int, default=100, help="validation frames (default 100)")
    p.add_argument("--mc", type=int, default=20, help="MC-dropout passes t (default 20)")
    p.add_argument("--seed", type=int, default=0, help="base seed (pool; held-out +1000, validation +2000)")
    p.add_argument(
        "--workers", type=int, default=None, help="scene services to start (default: one per core)"
    )
    p.add_argument(
        "--rotation",
        choices=("upright", "so3"),
        default="upright",
        help="object orientations: upright (seen from 10-80 deg above its base, any azimuth; default) or so3",
    )
    p.add_argument("--backgrounds", default=None, help="folder of background photos for the composites")
    p.add_argument("--mesh", default=None, help="another mesh instead of the bundled object")
    p.add_argument("--camera", default=None, help="another camera file instead of the bundled one")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--scene", nargs="+", default=None, help="scene_server endpoints (default: start them)")
    p.add_argument("--nn", default=None, help="nn_server endpoint (default: start one on loopback)")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------- set-up


def set_threads() -> None:
    """One thread per library in this process and in the services it starts (before GL/torch load)."""
    from keyloc.render.gl import one_thread_env
    from protocol.threads import configure_threads

    one_thread_env()
    os.environ.setdefault("MPLBACKEND", "Agg")
    configure_threads()


def machine_info() -> dict:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {
        "cpu": model,
        "cpu_count": os.cpu_count(),
        "load_avg_at_start": load,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "threads": os.environ.get("KEYLOC_THREADS"),
    }


def demo_config(camera, rotation: str = "upright", heldout: bool = False):
    """The randomization of the demo: the camera's intrinsics, the object 0.25-0.4 m away, upright (a table-top
    view: camera 10-80 deg above the object's base plane, any azimuth) or uniform on SO(3), fully in view,
    procedural backgrounds, distractors; the held-out and validation sets have occluders in 60 % of frames."""
    import dataclasses

    from keyloc.control.randomize import RandomizationConfig

    K = camera.K
    cfg = RandomizationConfig(
        width=camera.width,
        height=camera.height,
        fx=float(K[0, 0]),
        fy=float(K[1, 1]),
        cx=float(K[0, 2]),
        cy=float(K[1, 2]),
        distance_range_m=(0.25, 0.4),
        rotation_mode=rotation,
    )
    return dataclasses.replace(cfg, occluder_probability=0.6) if heldout else cfg


class Log:
    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.timing: dict[str, float] = {}
        self._mark = self.t0

    def __call__(self, msg: str) -> None:
        print(f"[demo {time.monotonic() - self.t0:5.0f} s] {msg}", file=sys.stderr, flush=True)

    def step(self, name: str) -> None:
        now = time.monotonic()
        self.timing[name] = now - self._mark
        self._mark = now


# ---------------------------------------------------------------------------------------------- stages


def seed_keypoints(scene, mesh_path: Path, camera, out: Path, n: int, seed: int, log) -> tuple:
    """fps (trained) and surf (display) keypoint sets by the scene service, and keypoints.png."""
    import numpy as np

    from clients.demo_report import keypoints_figure
    from clients.predictor import load_keypoint_set

    mesh_info = scene.load_mesh(path=str(mesh_path), units="auto", timeout_s=120)
    mesh_id = mesh_info["mesh_id"]
    kp_path, surf_path = out / "keypoints_fps.json", out / "keypoints_surf.json"
    seeded = {}
    for method, path in (("fps", kp_path), ("surf", surf_path)):
        seeded[method] = scene.seed(
            mesh_id=mesh_id, method=method, n=n, seed=seed, out=str(path), timeout_s=300
        )
        for w in seeded[method].get("warnings") or []:
            log(f"seed {method}: {w}")
    keypoints = load_keypoint_set(kp_path)
    surf_xyz = np.array([k["xyz"] for k in seeded["surf"]["keypoints"]["keypoints"]], np.float64)
    surf_source = sorted({k["source"] for k in seeded["surf"]["keypoints"]["keypoints"]})
    sets = {"fps (trained)": keypoints.xyz, f"{'/'.join(surf_source)} (display)": surf_xyz}
    keypoints_figure(scene, mesh_id, camera, sets, out / "keypoints.png")
    return kp_path, surf_path, keypoints, surf_source


def render_data(
    args, scene_eps: list[str], mesh_path: Path, kp_path: Path, camera, out: Path, n_pool: int, log
):
    """The view pool through the scene services, then the held-out and validation sets."""
    from clients.cmd_pool import render_pool
    from keyloc.control.generate import generate

    cfg = demo_config(camera, args.rotation)
    s = render_pool(
        str(mesh_path), str(kp_path), n_pool, str(out / "pool"), seed=args.seed, config=cfg,
        scene=scene_eps, progress=not args.no_progress,
    )  # fmt: skip
    log(
        f"pool: {s['n_views']} views at {s['views_per_s']:.0f} views/s through {len(scene_eps)} scene services"
    )
    held_cfg = demo_config(camera, args.rotation, heldout=True)
    for d, n, seed in ((out / "heldout", args.heldout, args.seed + 1000), (out / "validation", args.validation, args.seed + 2000)):  # fmt: skip
        generate(
            str(mesh_path), str(kp_path), n, str(d), seed=seed, config=held_cfg, split="test",
            workers=max(1, len(scene_eps)), progress=not args.no_progress,
        )  # fmt: skip
    return cfg, held_cfg, s


def train(nn, args, lm, kp_path: Path, model_path: Path, pool_dir: Path, net: dict, log) -> dict:
    """Both stages on the NN service from the pool, for --minutes; returns the final train_status."""
    from clients.stream import two_stage_config

    kp_json = json.loads(kp_path.read_text())
    nn.load(config=two_stage_config(kp_json, lm, net["two_stage"], args.seed), timeout_s=120)
    # the localiser stops first; then the keypoint stage takes the cores the scene services leave idle
    nn.train_start(
        source="pool",
        pool=str(pool_dir),
        minutes=float(args.minutes),
        threads=os.cpu_count() or 1,
        backgrounds=str(Path(args.backgrounds).resolve()) if args.backgrounds else None,
        timeout_s=120,
        wait_busy_s=60,
    )
    last = 0.0
    while True:
        time.sleep(1.0)
        st = nn.train_status(timeout_s=10)
        if st.get("error"):
            raise RuntimeError(f"training failed on the NN service: {st['error']}")
        now = time.monotonic()
        if not args.no_progress and now - last > 1.0:
            last = now
            parts = [
                f"{k} {v['step']} steps ({v['steps_per_s'] or 0:.2f}/s) loss {v['loss_ema'] or 0:.3g}"
                for k, v in st["stages"].items()
            ]
            # the stage with the longest budget (the keypoint network) tells how much of the training is done
            prog = min(v["progress"] for v in st["stages"].values())
            sys.stderr.write("\r" + f"train {prog:4.0%} | " + " | ".join(parts) + "   ")
            sys.stderr.flush()
        if st.get("finished") and not st.get("training"):
            break
    if not args.no_progress:
        sys.stderr.write("\n")
    nn.save(path=str(model_path), timeout_s=120, wait_busy_s=60)
    log(
        "trained: "
        + ", ".join(
            f"{k} {v['step']} steps, data wait {v['data_wait_fraction']:.1%}" for k, v in st["stages"].items()
        )
    )
    return st


def rewrite_checkpoint(model_path: Path, calibration: dict | None = None, config: dict | None = None) -> None:
    """Store the calibration and the chosen settings in the checkpoint (atomic, nn_server.checkpoint)."""
    import torch

    torch.set_num_threads(1)
    from nn_server import checkpoint as C

    ck = C.load_checkpoint(model_path)
    if calibration is not None:
        ck["calibration"] = calibration
    if config:
        ck["two_stage"]["config"].update(config)
    C.save_checkpoint(model_path, ck)


def validate(scene_ep, nn_ep, model_path, keypoints, val_dir, mc: int, lm, log) -> dict:
    """Decoder, refine pass and covariance calibration chosen on the validation set through the services
    (clients/two_stage_settings.py), then stored in the checkpoint."""
    from clients.predictor import PredictConfig, Predictor

    from .two_stage_settings import choose_and_calibrate, dataset_records

    def predict(decoder: str, refine: bool, t: int) -> list[dict]:
        with Predictor(scene_ep, nn_ep, model_path, keypoints, PredictConfig(mc=t, refine=refine)) as pr:
            pr.nn_args = {"decoder": decoder}
            return dataset_records(val_dir, pr.estimate)

    chosen = choose_and_calibrate(predict, mc, lm.mesh.vertices, lm.diameter, log)
    rewrite_checkpoint(
        model_path, chosen["calibration"], {"decoder": chosen["decoder"], "refine": chosen["refine"]}
    )
    return chosen


def evaluate(args_list: list[str]) -> int:
    """`keyloc evaluate` with its own parser (so its defaults apply)."""
    from clients import cmd_evaluate

    p = argparse.ArgumentParser(prog="keyloc")
    sub = p.add_subparsers(dest="command")
    cmd_evaluate.add_parser(sub)
    ns = p.parse_args(["evaluate", *args_list])
    return int(ns.func(ns) or 0)


# ---------------------------------------------------------------------------------------------- run


def _services(args, log):
    """(context manager yielding (scene endpoints, nn endpoint))."""
    import contextlib

    from clients.services import services, start

    @contextlib.contextmanager
    def cm():
        started = []
        with services(nn=args.nn, need=("nn",)) as (_s, nn_ep):
            try:
                eps = list(args.scene or [])
                if not eps:
                    for _ in range(args.workers or max(1, min(4, os.cpu_count() or 1))):
                        s = start("scene_server")
                        started.append(s)
                        eps.append(s.endpoint)
                yield eps, nn_ep
            finally:
                for s in started:
                    s.stop()

    return cm()


def run(args) -> int:
    set_threads()
    from keyloc.assets import default_camera_path, default_object_path
    from keyloc.camera import load_camera
    from keyloc.control.generate import GenerateError
    from keyloc.mesh import load_mesh
    from protocol.client import RemoteError, ServiceTimeout
    from protocol.typed import NNClient, SceneClient

    from .cmd_pool import PoolRenderError
    from .demo_report import demo_numbers, report_markdown, summary_table, write_outputs

    log = Log()
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    out = Path(args.out or Path("runs") / f"demo-{stamp}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    mesh_path = Path(args.mesh or default_object_path()).resolve()
    camera = load_camera(args.camera or default_camera_path())
    net = NETS[args.net]
    n_pool = args.pool or net["pool"]
    machine = machine_info()
    model_path = out / "model.pt"
    log(f"output folder {out}")
    try:
        with _services(args, log) as (scene_eps, nn_ep):
            log.step("services")
            log(f"services: nn {nn_ep}, scene {' '.join(scene_eps)}")
            with SceneClient(scene_eps[0], name="keyloc-demo") as scene:
                kp_path, surf_path, keypoints, surf_source = seed_keypoints(
                    scene, mesh_path, camera, out, args.keypoints, args.seed, log
                )
            log.step("seed")
            train_cfg, held_cfg, pool_summary = render_data(
                args, scene_eps, mesh_path, kp_path, camera, out, n_pool, log
            )
            log.step("render")
            lm = load_mesh(mesh_path, "auto")
            with NNClient(nn_ep, name="keyloc-demo") as nn:
                status = train(nn, args, lm, kp_path, model_path, out / "pool", net, log)
            log.step("train")
            chosen = validate(
                scene_eps[0], nn_ep, model_path, keypoints, out / "validation", args.mc, lm, log
            )
            log.step("validate")
            ev = ["--model", str(model_path), "--dataset", str(out / "heldout"), "--keypoints", str(kp_path),
                  "--out", str(out / "evaluation"), "--split", "test", "--mc", str(args.mc), "--no-vsd",
                  "--scene", scene_eps[0], "--nn", nn_ep]  # fmt: skip
            if args.no_progress:
                ev.append("--no-progress")
            rc = evaluate(ev)
            if rc:
                print(f"keyloc demo: the evaluation failed (exit {rc})", file=sys.stderr)
                return rc
            log.step("evaluate")
    except (
        RemoteError,
        ServiceTimeout,
        GenerateError,
        PoolRenderError,
        RuntimeError,
        ValueError,
        OSError,
    ) as e:
        print(f"keyloc demo: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    eval_metrics = json.loads((out / "evaluation" / "metrics.json").read_text())
    results = demo_numbers(eval_metrics, out / "heldout", out / "pool", camera.width, camera.height)
    for name in ("contact_sheet.png", "pck_at_c.png", "precision_at_s.png", "add_accuracy.png"):
        if (out / "evaluation" / name).exists():
            shutil.copyfile(out / "evaluation" / name, out / name)
    log.timing["total"] = time.monotonic() - log.t0
    metrics = {
        "format": "keyloc.demo",
        "version": 2,
        "mesh": str(mesh_path),
        "camera": camera.to_json(),
        "machine": machine,
        "budget": {"minutes": args.minutes, "mc": args.mc, "net": args.net, "pool": n_pool},
        "scenario": {"rotation": args.rotation, "distance_m": list(train_cfg.distance_range_m)},
        "net": net,
        "keypoints": {
            "trained": str(kp_path),
            "method": "fps",
            "n": len(keypoints.names),
            "sha256": keypoints.sha256,
            "display": str(surf_path),
            "display_source": surf_source,
        },  # fmt: skip
        "pool": pool_summary,
        "training": status,
        "chosen_on_validation": chosen,
        "heldout": {
            "dir": str(out / "heldout"),
            "n_frames": args.heldout,
            "seed": args.seed + 1000,
            "occluder_probability": held_cfg.occluder_probability,
        },  # fmt: skip
        "results": results,
        "goals": GOALS,
        "timing_s": log.timing,
        "evaluation": str(out / "evaluation" / "metrics.json"),
    }
    write_outputs(out, metrics, report_markdown(metrics))
    print(f"keyloc demo ({args.minutes:g} min training, {machine['cpu_count']} CPUs):")
    print(summary_table(metrics))
    print(f"report: {out / 'report.md'}")
    return 0
