"""keyloc demo [--minutes M] [--out DIR] [--scene EP --nn EP]

The main job end to end on the bundled default object (scene_server/assets), from nothing but its CAD model and
a camera:

1. services: both started on loopback (or reached at --scene/--nn), one thread each (protocol/threads.py);
2. Generate (scene service ops load_mesh, seed): the trained keypoint set by farthest-point sampling (fps), and
   a surf set (the determinant-of-Hessian detector where OpenCV lacks SURF) drawn beside it for display;
3. Control (clients/stream.py): randomized frames rendered and streamed into training (train_frame) for
   --minutes, with the live progress line; then a checkpoint and the loss curve;
4. Convert: a held-out set rendered with another seed and more occluders (scene_server/control/generate.py), a
   calibration split with a third seed on which the covariance scale is fitted (nn_server/uncertainty/
   calibration.py), then `keyloc evaluate` (MC-dropout predict, PnP, every metric of the scoring library);
5. DIR (default runs/demo-<UTC time>/): report.md, metrics.json, the plots and an overlay contact sheet, plus
   the evaluation's own report in DIR/evaluation/. A short summary table and the path are printed.

Thread counts are set for a shared 2-core machine (KEYLOC_THREADS=1, torch 1 thread, LP_NUM_THREADS=1).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

# The renderer already randomizes pose, position and scale, so the trainer's extra affine jitter is switched off:
# in a few minutes of CPU training it only slows learning down (photometric augmentation stays on).
NO_GEOMETRIC = {"rotate_deg": 0.0, "scale": [1.0, 1.0], "translate": 0.0}
# Network presets: the default is sized for a 2-core CPU and a few minutes of training; tiny is for tests.
NETS = {
    "default": {
        "model_config": {"name": "hourglass", "features": 48, "depth": 4, "dropout_p": 0.1},
        "input": {"height": 192, "width": 256, "mode": "full"},
        "heatmap": {"stride": 4, "sigma_px": 8.0},
        "train": {
            "lr": 2e-3,
            "batch_size": 8,
            "warmup_steps": 20,
            "grad_clip": 10.0,
            "geometric": NO_GEOMETRIC,
        },
        "stream": {"ring_capacity": 384, "min_fill": 32, "fresh_max": 0.5, "intake_max": 8},
    },
    "tiny": {
        "model_config": {"name": "hourglass", "features": 32, "depth": 3, "dropout_p": 0.1},
        "input": {"height": 96, "width": 128, "mode": "full"},
        "heatmap": {"stride": 4, "sigma_px": 8.0},
        "train": {
            "lr": 3e-3,
            "batch_size": 8,
            "warmup_steps": 10,
            "grad_clip": 10.0,
            "geometric": NO_GEOMETRIC,
        },
        "stream": {"ring_capacity": 256, "min_fill": 16, "fresh_max": 0.5, "intake_max": 8},
    },
}
GOALS = {"pck5_visible": 0.9, "add_0.1d": 0.8}


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="the main job end to end on the bundled object: seed, stream-train, evaluate, report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--minutes", type=float, default=7.0, help="training budget in minutes (default 7)")
    p.add_argument("--out", default=None, help="output folder (default runs/demo-<UTC time>/)")
    p.add_argument("--net", choices=sorted(NETS), default="default", help="network preset (default: default)")
    p.add_argument(
        "-n", "--n-keypoints", dest="keypoints", type=int, default=10, help="keypoints to seed (default 10)"
    )
    p.add_argument("--heldout", type=int, default=50, help="held-out frames (default 50)")
    p.add_argument("--calib", type=int, default=30, help="calibration frames (default 30)")
    p.add_argument("--mc", type=int, default=20, help="MC-dropout passes t (default 20)")
    p.add_argument(
        "--seed", type=int, default=0, help="base seed (training frames; held-out +1000, calib +2000)"
    )
    p.add_argument(
        "--workers", type=int, default=1, help="scene worker processes streaming frames (default 1)"
    )
    p.add_argument(
        "--rotation",
        choices=("upright", "so3"),
        default="upright",
        help="object orientations: upright (seen from 10-80 deg above its base, any azimuth; default) or so3",
    )
    p.add_argument("--pnp", default="ransac+epnp_iterative", help="PnP spec (default ransac+epnp_iterative)")
    p.add_argument("--mesh", default=None, help="another mesh instead of the bundled object")
    p.add_argument("--camera", default=None, help="another camera file instead of the bundled one")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--scene", default=None, help="scene_server endpoint (default: start one on loopback)")
    p.add_argument("--nn", default=None, help="nn_server endpoint (default: start one on loopback)")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------- helpers


def set_threads() -> None:
    """One thread per library in this process and in the services it starts (before GL/torch load)."""
    os.environ.setdefault("KEYLOC_THREADS", "1")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("MPLBACKEND", "Agg")
    from protocol.threads import configure_threads
    from scene_server.control.generate import set_thread_env

    configure_threads()
    set_thread_env()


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
        load = os.getloadavg()
    except OSError:
        load = None
    return {
        "cpu": model,
        "cpu_count": os.cpu_count(),
        "load_avg_at_start": list(load) if load else None,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "threads": os.environ.get("KEYLOC_THREADS"),
    }


def demo_config(camera, rotation: str = "upright", heldout: bool = False):
    """The randomization of the demo: the camera's intrinsics, the object 0.25-0.4 m away, upright (a table-top
    view: camera 10-80 deg above the object's base plane, any azimuth) or uniform on SO(3), procedural
    backgrounds (no files needed), distractors; the held-out set has occluders in 60 % of its frames."""
    from scene_server.control.randomize import RandomizationConfig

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
    if heldout:
        cfg = dataclasses.replace(cfg, occluder_probability=0.6)
    return cfg


def mean_training_uv(cfg, seed: int, n_frames: int, kp_xyz) -> object:
    """[K, 2] mean GT location of each keypoint over the streamed frames 0..n-1 where it lies in the image:
    the constant predictor's guess. Exact without rendering (renders are pinhole: GT uv = K (R x + t))."""
    import numpy as np

    from scene_server.camera import project
    from scene_server.control.randomize import sample_frame

    s = np.zeros((len(kp_xyz), 2))
    c = np.zeros(len(kp_xyz))
    for i in range(max(1, n_frames)):
        fp = sample_frame(cfg, seed, i)
        R, t = fp.pose()
        uv, z = project(kp_xyz, fp.K_array(), R, t)
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= fp.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= fp.height)
        s[ok] += uv[ok]
        c[ok] += 1
    return s / np.maximum(c, 1)[:, None]


def keypoints_figure(scene, mesh_id: str, camera, sets: dict, path: Path) -> Path:
    """The object rendered by the scene service with each keypoint set drawn over it (two views)."""
    import cv2
    import numpy as np

    from scene_server.control.randomize import axis_angle_to_matrix

    K = camera.K
    tiles = []
    for axis, angle in (((1.0, 0.4, 0.2), 2.3), ((-0.3, 1.0, 0.5), 2.6)):
        a = np.asarray(axis) / np.linalg.norm(axis)
        R = axis_angle_to_matrix(a, angle)
        t = np.array([0.0, 0.0, 0.32])
        args = {
            "mesh_id": mesh_id,
            "R": R.tolist(),
            "t": t.tolist(),
            "K": K.tolist(),
            "width": camera.width,
            "height": camera.height,
            "options": {"ambient": [0.5, 0.5, 0.5], "bg_color": [235, 235, 235], "antialias": True},
        }
        _, bufs = scene.call("render", args, timeout_s=60)
        img = np.ascontiguousarray(bufs["rgb"]).copy()
        for (_name, xyz), colour, marker in zip(
            sets.items(), ((220, 30, 30), (20, 90, 230)), (cv2.MARKER_SQUARE, cv2.MARKER_TILTED_CROSS)
        ):
            res, pbufs = scene.call(
                "project",
                {
                    "mesh_id": mesh_id,
                    "R": R.tolist(),
                    "t": t.tolist(),
                    "K": K.tolist(),
                    "width": camera.width,
                    "height": camera.height,
                },
                {"points": np.ascontiguousarray(xyz, np.float64)},
                timeout_s=60,
            )
            uv, vis = pbufs["uv"], pbufs["vis"]
            for (u, v), code in zip(uv, vis):
                if not np.all(np.isfinite([u, v])):
                    continue
                thick = 2 if code == 3 else 1  # visible: bold; hidden: thin
                cv2.drawMarker(img, (int(round(u)), int(round(v))), colour, marker, 12, thick, cv2.LINE_AA)
        tiles.append(img)
    sheet = np.hstack(tiles)
    y = 22
    for (name, _), colour in zip(sets.items(), ((220, 30, 30), (20, 90, 230))):
        cv2.putText(sheet, name, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 2, cv2.LINE_AA)
        y += 24
    cv2.imwrite(str(path), sheet[:, :, ::-1])
    return path


def write_calibration(model_path: Path, calibration: dict) -> None:
    """Store the fitted covariance calibration in the checkpoint (atomic rewrite through nn_server.checkpoint)."""
    import torch

    torch.set_num_threads(1)
    from nn_server import checkpoint as C

    ck = C.load_checkpoint(model_path)
    ck["calibration"] = calibration
    C.save_checkpoint(model_path, ck)


def calibrate(scene_ep, nn_ep, model_path: Path, keypoints, dataset_dir: Path, mc: int, log) -> dict:
    """Fit the covariance scale of the NN service's default method on a calibration split (visible keypoints),
    so that coverage at s = 1 matches the 2-D ideal 0.393 (nn_server/uncertainty/calibration.py)."""
    import numpy as np

    from nn_server.uncertainty.calibration import fit_from_errors
    from scene_server.control.bop_reader import Dataset
    from scene_server.convert.pipeline import PredictConfig, Predictor

    ds = Dataset(dataset_dir, "test")
    errs, covs, method = [], [], None
    with Predictor(scene_ep, nn_ep, model_path, keypoints, PredictConfig(mc=mc)) as pr:
        for s, i in ds.frames():
            fr = ds.frame(s, i)
            inst = fr.instances[0]
            nn = pr.nn_predict(ds.load_rgb(fr))
            method = (nn.get("covariance") or {}).get("method", method)
            uv = np.array([k["uv"] for k in nn["keypoints"]], np.float64)
            cov = np.array([k["cov"] for k in nn["keypoints"]], np.float64)
            vis = np.asarray(inst.vis) == 3
            errs.append(uv[vis] - inst.uv[vis])
            covs.append(cov[vis])
    err, cov = np.concatenate(errs), np.concatenate(covs)
    cal = fit_from_errors(err, {method or "moments": cov}, t=mc)
    write_calibration(model_path, cal.to_dict())
    log(f"calibration: {method} covariances x {cal.scales[method or 'moments']:.3g} ({len(err)} keypoints)")
    return {"method": method, **cal.to_dict()}


def evaluate(args_list: list[str]) -> int:
    """`keyloc evaluate` with its own parser (so its defaults apply)."""
    from clients import cmd_evaluate

    p = argparse.ArgumentParser(prog="keyloc")
    sub = p.add_subparsers(dest="command")
    cmd_evaluate.add_parser(sub)
    ns = p.parse_args(["evaluate", *args_list])
    return int(ns.func(ns) or 0)


def demo_numbers(eval_metrics: dict, heldout_dir: Path, constant_uv, width: int, height: int) -> dict:
    """The demo's headline figures from the evaluation's per-target errors and the held-out ground truth."""
    import numpy as np

    from scene_server.control.bop_reader import Dataset
    from scene_server.convert import keypoint_error as ke

    run = next(iter(eval_metrics["runs"].values()))
    agg, per = run["aggregate"], run["per_target"]
    ds = Dataset(heldout_dir, "test")
    e_all, vis_all, inf_all, e_const = [], [], [], []
    for m in per:
        fr = ds.frame(int(m["scene_id"]), int(m["im_id"]))
        inst = next(i for i in fr.instances if i.gt_id == m["gt_id"])
        err = np.array([np.inf if e is None else e for e in m["kp_err_px"]], np.float64)
        e_all.append(err)
        vis_all.append(np.asarray(inst.vis) == 3)
        inf_all.append(ke.in_frame(inst.uv, width, height))
        e_const.append(np.linalg.norm(constant_uv - inst.uv, axis=1))
    e, vis, inf, ec = map(np.concatenate, (e_all, vis_all, inf_all, e_const))

    def frac(x, mask, c):
        return float((x[mask] <= c).mean()) if mask.any() else None

    pck10 = frac(e, inf, 10.0)
    pck10_c = frac(ec, inf, 10.0)
    ps = agg["keypoints"]["precision_at_s"]
    s_list = list(ps["s"])

    def cov_at(s):
        return ps["chi2"][s_list.index(s)] if ps["chi2"] is not None and s in s_list else None

    err = agg["errors"]
    return {
        "n_frames": len(per),
        "n_visible": int(vis.sum()),
        "n_inframe": int(inf.sum()),
        "pck5_visible": frac(e, vis, 5.0),
        "pck5_inframe": frac(e, inf, 5.0),
        "pck10_inframe": pck10,
        "pck10_constant_inframe": pck10_c,
        "pck10_ratio_to_constant": (pck10 / pck10_c) if pck10 is not None and pck10_c else None,
        "add_0.1d": agg["recall"]["add_0.1d"],
        "ad_0.1d": agg["recall"]["ad_0.1d"],
        "5deg_5cm": agg["recall"]["5deg_5cm"],
        "success_rate": agg["success_rate"],
        "re_median_deg": err["re_deg"]["median"],
        "te_median_mm": None if err["te_m"]["median"] is None else 1e3 * err["te_m"]["median"],
        "kp_err_median_visible_px": float(np.median(e[vis])) if vis.any() else None,
        "coverage_s1": cov_at(1.0),
        "coverage_s2": cov_at(2.0),
        "coverage_ideal_s1": 1 - float(np.exp(-0.5)),
        "coverage_ideal_s2": 1 - float(np.exp(-2.0)),
        "bop_ar_mssd": agg["bop19"].get("ar_mssd"),
        "bop_ar_mspd": agg["bop19"].get("ar_mspd"),
    }


def _f(v, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def report_markdown(m: dict) -> str:
    r, tr, tm, mc = m["results"], m["training"], m["timing_s"], m["machine"]
    lines = [
        "# keyloc demo",
        "",
        f"A keypoint pose estimator trained from nothing but a CAD model ({m['mesh']}) and a camera, in "
        f"{m['budget']['minutes']:g} minutes of streamed training, evaluated on {r['n_frames']} held-out renders "
        f"(another seed, occluders in {m['heldout']['occluder_probability']:.0%} of the frames). Scenario: "
        f"{m['scenario']['rotation']} orientations, object {m['scenario']['distance_m'][0]:g}-"
        f"{m['scenario']['distance_m'][1]:g} m from the camera, procedural backgrounds, distractors; PnP "
        f"{m['scenario']['pnp']}.",
        "",
        f"Machine: {mc['cpu']}, {mc['cpu_count']} CPU(s), KEYLOC_THREADS={mc['threads']}, load average at start "
        f"{', '.join(f'{x:.1f}' for x in mc['load_avg_at_start'] or [])}. Total wall time {tm['total']:.0f} s.",
        "",
        "## Results (held-out renders)",
        "",
        "| figure | value | goal |",
        "|---|---|---|",
        f"| PCK@5px, visible keypoints | {_f(r['pck5_visible'])} | ≥ {GOALS['pck5_visible']} |",
        f"| PCK@5px, in-frame keypoints (occluded included) | {_f(r['pck5_inframe'])} | – |",
        f"| PCK@10px in-frame: model / constant predictor | {_f(r['pck10_inframe'])} / "
        f"{_f(r['pck10_constant_inframe'])} | model ≥ 2x constant |",
        f"| ADD < 0.1 d recall | {_f(r['add_0.1d'])} | ≥ {GOALS['add_0.1d']} |",
        f"| 5° 5 cm recall | {_f(r['5deg_5cm'])} | – |",
        f"| PnP success | {_f(r['success_rate'])} | – |",
        f"| median rotation / translation error | {_f(r['re_median_deg'], 2)}° / {_f(r['te_median_mm'], 1)} mm | – |",
        f"| median keypoint error, visible | {_f(r['kp_err_median_visible_px'], 2)} px | – |",
        f"| covariance coverage at s = 1 / 2 (calibrated) | {_f(r['coverage_s1'])} / {_f(r['coverage_s2'])} | "
        f"ideal {r['coverage_ideal_s1']:.3f} / {r['coverage_ideal_s2']:.3f} |",
        f"| BOP AR_MSSD / AR_MSPD | {_f(r['bop_ar_mssd'])} / {_f(r['bop_ar_mspd'])} | – |",
        "",
        "Pixels are original 640x480 image pixels. PCK@c: fraction of keypoints within c px of ground truth "
        "(misses count). The constant predictor puts every keypoint at its mean location over the training "
        "frames. Coverage: fraction of in-frame keypoints inside the Mahalanobis radius s of their predicted "
        f"covariance, after scaling the covariances by {_f(m['calibration'].get('scale'), 3)} fitted on "
        f"{m['calibration'].get('n_keypoints', 0)} visible keypoints of a separate calibration split.",
        "",
        "## Steps",
        "",
        "| step | module | seconds |",
        "|---|---|---|",
        f"| start services | clients/services.py | {tm['services']:.1f} |",
        f"| Generate: load mesh, seed fps + surf keypoints | scene_server/generate/ (ops load_mesh, seed) | "
        f"{tm['seed']:.1f} |",
        f"| Control: stream randomized frames into training | clients/stream.py, nn_server/online.py | "
        f"{tm['stream']:.1f} |",
        f"| render held-out and calibration sets | scene_server/control/generate.py | {tm['render_eval']:.1f} |",
        f"| calibrate covariances | nn_server/uncertainty/calibration.py | {tm['calibrate']:.1f} |",
        f"| Convert: predict (MC t={m['budget']['mc']}), PnP, score | clients/cmd_evaluate.py, "
        f"scene_server/convert/ | {tm['evaluate']:.1f} |",
        "",
        f"Training: {tr.get('frames_sent')} frames streamed ({_f(tr.get('frames_per_s'), 2)}/s), "
        f"{tr.get('steps')} steps of batch {m['net']['train']['batch_size']}, final loss {_f(tr.get('loss'), 5)}; "
        f"network {m['net']['model_config']}, input {m['net']['input']['width']}x{m['net']['input']['height']} "
        f"({m['net']['input']['mode']} image), heatmap stride {m['net']['heatmap']['stride']}.",
        "",
        "## Pictures",
        "",
        "Keypoint sets (red squares: fps, trained; blue crosses: surf/doh, display; bold = visible):",
        "",
        "![keypoints](keypoints.png)",
        "",
        "![loss](loss.png)",
        "",
        "Held-out overlays (cyan: ground-truth outline, green: estimate, red: keypoints, yellow: 2-sigma ellipses):",
        "",
        "![contact sheet](contact_sheet.png)",
        "",
        "![PCK@c](pck_at_c.png) ![precision@s](precision_at_s.png) ![ADD](add_accuracy.png)",
        "",
        "Every metric of the scoring library, per target: evaluation/metrics.json and evaluation/report.md.",
        "",
    ]
    return "\n".join(lines)


def summary_table(m: dict) -> str:
    r = m["results"]
    rows = [
        ("PCK@5px visible", _f(r["pck5_visible"]), f">= {GOALS['pck5_visible']}"),
        ("PCK@5px in-frame", _f(r["pck5_inframe"]), ""),
        ("PCK@10px model/const", f"{_f(r['pck10_inframe'])}/{_f(r['pck10_constant_inframe'])}", ">= 2x"),
        ("ADD<0.1d recall", _f(r["add_0.1d"]), f">= {GOALS['add_0.1d']}"),
        ("coverage s=2", _f(r["coverage_s2"]), f"ideal {r['coverage_ideal_s2']:.3f}"),
        ("wall time", f"{m['timing_s']['total']:.0f} s", ""),
    ]
    w = max(len(a) for a, _, _ in rows)
    return "\n".join(f"  {a.ljust(w)}  {b:>12}  {c}" for a, b, c in rows)


# ---------------------------------------------------------------------------------------------- run


def run(args) -> int:
    set_threads()
    import numpy as np

    from protocol import keyloc_version
    from protocol.client import Client, RemoteError, ServiceTimeout
    from scene_server.assets import default_camera_path, default_object_path
    from scene_server.camera import load_camera
    from scene_server.control.generate import GenerateError, generate
    from scene_server.convert.pipeline import load_keypoint_set

    from .services import services
    from .stream import StreamError, StreamOptions, stream

    t_start = time.monotonic()
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    out = Path(args.out or Path("runs") / f"demo-{stamp}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    mesh_path = Path(args.mesh or default_object_path()).resolve()
    camera = load_camera(args.camera or default_camera_path())
    net = json.loads(json.dumps(NETS[args.net]))
    machine = machine_info()
    timing: dict = {}

    def log(msg: str) -> None:
        print(f"[demo {time.monotonic() - t_start:5.0f} s] {msg}", file=sys.stderr, flush=True)

    log(f"output folder {out}")
    try:
        t0 = time.monotonic()
        with services(scene=args.scene, nn=args.nn) as (scene_ep, nn_ep):
            timing["services"] = time.monotonic() - t0
            log(f"services: scene {scene_ep}, nn {nn_ep}")

            # 2. Generate: fps keypoints (trained) and surf keypoints (display), by the scene service
            t0 = time.monotonic()
            scene = Client(scene_ep, name="keyloc-demo")
            mesh_info, _ = scene.call("load_mesh", {"path": str(mesh_path), "units": "auto"}, timeout_s=120)
            mesh_id = mesh_info["mesh_id"]
            kp_path, surf_path = out / "keypoints_fps.json", out / "keypoints_surf.json"
            seeded = {}
            for method, path in (("fps", kp_path), ("surf", surf_path)):
                res, _ = scene.call(
                    "seed",
                    {
                        "mesh_id": mesh_id,
                        "method": method,
                        "n": args.keypoints,
                        "seed": args.seed,
                        "out": str(path),
                    },
                    timeout_s=300,
                )
                seeded[method] = res
                for w in res.get("warnings") or []:
                    log(f"seed {method}: {w}")
            keypoints = load_keypoint_set(kp_path)
            surf_xyz = np.array([k["xyz"] for k in seeded["surf"]["keypoints"]["keypoints"]], np.float64)
            surf_source = sorted({k["source"] for k in seeded["surf"]["keypoints"]["keypoints"]})
            keypoints_figure(
                scene,
                mesh_id,
                camera,
                {"fps (trained)": keypoints.xyz, f"{'/'.join(surf_source)} (display)": surf_xyz},
                out / "keypoints.png",
            )
            scene.close()
            timing["seed"] = time.monotonic() - t0
            log(f"seeded {args.keypoints} fps keypoints ({kp_path.name}) and a {'/'.join(surf_source)} set")

            # 3. Control: configure the network, then stream randomized frames into training
            t0 = time.monotonic()
            train_cfg = demo_config(camera, args.rotation)
            model_path = out / "model.pt"
            nn = Client(nn_ep, name="keyloc-demo")
            cfg = {
                **net,
                "model_config": {**net["model_config"], "num_keypoints": len(keypoints.names)},
                "keypoints_sha256": keypoints.sha256,
                "keypoint_names": keypoints.names,
            }
            nn.call("load", {"config": cfg}, timeout_s=120, wait_busy_s=60.0)
            st, _ = nn.call("train_status", {}, timeout_s=10)
            summary = stream(
                StreamOptions(
                    mesh=str(mesh_path),
                    keypoints=str(kp_path),
                    out=str(model_path),
                    minutes=args.minutes,
                    workers=args.workers,
                    seed=args.seed,
                    config=train_cfg,
                    nn=nn_ep,
                    send_prior=False,
                    save_every_s=1e9,
                    progress=not args.no_progress,
                    loss_png=str(out / "loss.png"),
                )
            )
            status = summary.get("status") or {}
            # stop training: the saved checkpoint is what gets evaluated, and the CPU is needed for rendering
            nn.call("load", {"path": str(model_path)}, timeout_s=120, wait_busy_s=60.0)
            nn.close()
            timing["stream"] = time.monotonic() - t0
            training = {
                "frames_sent": summary.get("frames_sent"),
                "frames_per_s": summary.get("frames_per_s"),
                "steps": status.get("step"),
                "steps_per_s": status.get("steps_per_s"),
                "loss": status.get("loss"),
                "fresh_fraction": status.get("fresh_fraction"),
                "seconds": summary.get("seconds"),
                "seed": args.seed,
                "randomization": train_cfg_for_mesh(train_cfg, mesh_path).to_json(),
                "device": (st.get("model") or {}).get("device"),
                "bf16": (st.get("model") or {}).get("bf16"),
            }
            log(f"trained {training['steps']} steps on {training['frames_sent']} streamed frames")

            # 4. Convert: held-out and calibration renders, calibration, evaluation
            t0 = time.monotonic()
            held_cfg = demo_config(camera, args.rotation, heldout=True)
            heldout_dir, calib_dir = out / "heldout", out / "calibration"
            for d, n, seed in (
                (heldout_dir, args.heldout, args.seed + 1000),
                (calib_dir, args.calib, args.seed + 2000),
            ):
                generate(
                    str(mesh_path),
                    str(kp_path),
                    n,
                    str(d),
                    seed=seed,
                    config=held_cfg,
                    split="test",
                    progress=not args.no_progress,
                )
            timing["render_eval"] = time.monotonic() - t0
            t0 = time.monotonic()
            calibration = calibrate(scene_ep, nn_ep, model_path, keypoints, calib_dir, args.mc, log)
            timing["calibrate"] = time.monotonic() - t0
            t0 = time.monotonic()
            eval_dir = out / "evaluation"
            ev_args = [
                "--model", str(model_path), "--dataset", str(heldout_dir), "--keypoints", str(kp_path),
                "--out", str(eval_dir), "--split", "test", "--mc", str(args.mc), "--no-vsd", "--pnp", args.pnp,
                "--scene", scene_ep, "--nn", nn_ep,
            ]  # fmt: skip
            if args.no_progress:
                ev_args.append("--no-progress")
            rc = evaluate(ev_args)
            if rc:
                print(f"keyloc demo: the evaluation failed (exit {rc})", file=sys.stderr)
                return rc
            timing["evaluate"] = time.monotonic() - t0
    except (RemoteError, ServiceTimeout, StreamError, GenerateError, RuntimeError, ValueError, OSError) as e:
        print(f"keyloc demo: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1

    # 5. report
    eval_metrics = json.loads((eval_dir / "metrics.json").read_text())
    const_uv = mean_training_uv(
        train_cfg_for_mesh(train_cfg, mesh_path), args.seed, training["frames_sent"] or 0, keypoints.xyz
    )
    results = demo_numbers(eval_metrics, heldout_dir, const_uv, camera.width, camera.height)
    for name in ("contact_sheet.png", "pck_at_c.png", "precision_at_s.png", "add_accuracy.png"):
        if (eval_dir / name).exists():
            shutil.copyfile(eval_dir / name, out / name)
    timing["total"] = time.monotonic() - t_start
    metrics = {
        "format": "keyloc.demo",
        "version": 1,
        "keyloc_version": keyloc_version(),
        "mesh": str(mesh_path),
        "camera": camera.to_json(),
        "machine": machine,
        "budget": {"minutes": args.minutes, "mc": args.mc, "net": args.net},
        "scenario": {
            "rotation": args.rotation,
            "distance_m": list(train_cfg.distance_range_m),
            "pnp": args.pnp,
        },
        "net": net,
        "keypoints": {
            "trained": str(kp_path),
            "method": "fps",
            "n": len(keypoints.names),
            "sha256": keypoints.sha256,
            "display": str(surf_path),
            "display_source": surf_source,
        },
        "training": training,
        "heldout": {
            "dir": str(heldout_dir),
            "n_frames": args.heldout,
            "seed": args.seed + 1000,
            "occluder_probability": held_cfg.occluder_probability,
        },
        "calibration": {
            "dir": str(calib_dir),
            "n_frames": args.calib,
            "seed": args.seed + 2000,
            "method": calibration.get("method"),
            "scale": (calibration.get("scales") or {}).get(calibration.get("method") or "moments"),
            "n_keypoints": calibration.get("n_keypoints"),
        },
        "constant_predictor_uv": const_uv.tolist(),
        "results": results,
        "goals": GOALS,
        "timing_s": timing,
        "evaluation": str(eval_dir / "metrics.json"),
    }
    from scene_server.convert.evaluate import clean_json

    (out / "metrics.json").write_text(json.dumps(clean_json(metrics), indent=1, allow_nan=False))
    (out / "report.md").write_text(report_markdown(metrics))
    for name in (
        "report.md",
        "metrics.json",
        "keypoints.png",
        "loss.png",
        "contact_sheet.png",
        "pck_at_c.png",
        "precision_at_s.png",
        "add_accuracy.png",
        "model.pt",
        "keypoints_fps.json",
        "keypoints_surf.json",
    ):
        if (out / name).exists():
            print(f"wrote {out / name}")
    print(f"keyloc demo ({args.minutes:g} min training, {machine['cpu_count']} CPUs):")
    print(summary_table(metrics))
    print(f"report: {out / 'report.md'}")
    return 0


def train_cfg_for_mesh(cfg, mesh_path: Path):
    """The stream's config with the object's geometry filled in, exactly as clients/stream.py fills it."""
    from scene_server.control.randomize import for_mesh
    from scene_server.mesh import load_mesh

    return for_mesh(cfg, load_mesh(mesh_path, "auto").mesh)
