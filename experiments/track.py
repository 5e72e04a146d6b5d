"""Issue 30's measurements of `keyloc track`: a 300-frame rendered sequence of the demo object (2 s still, then
moving; a pole crossing, then a panel hiding the object fully for ~10 frames), tracked through the services at
t = 1 and t = 20 MC-dropout passes, against per-frame predict (localiser + the model's refine pass) on the same
frames.

    python experiments/track.py --model /tmp/demo_run/model.pt --keypoints /tmp/demo_run/keypoints_fps.json \
        --calibrate --out experiments/reports/track          # sequences and tracks go to --work (/tmp/keyloc-track)
    python experiments/track.py ... --frames 60 --out /tmp/x --work /tmp/x  # a quicker run

Reported (report.md, metrics.json): ADD<0.1d recall of the tracked and per-frame poses (all frames, and the
frames with the object at least 10 % visible), jitter of the still object (mean ADD between consecutive
estimates over the first 2 s), mean NEES of the filtered pose (and of per-frame PnP's own cov6), recovery after
the full occlusion (frames from reappearance to the first correct updated pose), frames/s of the tracking loop
(images already decoded; services started beforehand), with the CPU model and `uptime` load beside each figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from keyloc.render.gl import default_platform  # noqa: E402

default_platform()
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("KEYLOC_THREADS", "1")

import numpy as np  # noqa: E402

MESH = REPO / "keyloc/assets/default_object/default_object.obj"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def render(out: Path, keypoints: str, n: int, blur: int, look_seed: int = 0, name: str = "sequence") -> Path:
    from keyloc.control.randomize import RandomizationConfig
    from keyloc.track.sequence import demo_sequence, render_sequence

    seq_dir = out / name
    if (seq_dir / "test" / "000000" / "scene_gt.json").exists():
        return seq_dir
    rc = RandomizationConfig(
        fx=615.0, fy=615.0, cx=319.5, cy=239.5, rotation_mode="upright", distance_range_m=(0.25, 0.4)
    )  # fmt: skip (the demo's camera and scenario)
    seq = dataclasses.replace(demo_sequence(n, 30.0, blur), look_seed=look_seed)
    res = render_sequence(MESH, keypoints, seq_dir, seq, rc, progress=True)
    print(f"rendered {n} frames in {res['seconds']:.1f} s", flush=True)
    return seq_dir


def per_frame(predictor, images, K, size) -> tuple[list, list, float, list]:
    """(poses, cov6s, seconds, every pose) of per-frame predict (predictor.estimate: localiser, the model's refine
    pass): poses counts those with a valid confidence, every pose any PnP success."""
    poses, covs, every = [], [], []
    t0 = time.perf_counter()
    for img in images:
        est = predictor.estimate(img, K, size)
        p = est["pose"]
        ok = p.get("success") and est["confidence"].get("valid", True)
        poses.append((np.asarray(p["R"]), np.asarray(p["t"])) if ok else None)
        covs.append(np.asarray(p["cov6"]) if ok and p.get("cov6") is not None else None)
        every.append((np.asarray(p["R"]), np.asarray(p["t"])) if p.get("success") else None)
    return poses, covs, time.perf_counter() - t0, every


def tracked(predictor, images, K, size, config) -> tuple[list, float]:
    """(TrackFrame records, seconds) of `keyloc track`'s loop (clients/cmd_track.py track_frames) over the images."""
    from clients.cmd_track import track_frames
    from keyloc.camera import Camera

    camera = Camera(K=np.asarray(K).tolist(), width=size[0], height=size[1])
    t0 = time.perf_counter()
    recs = [fr.to_json() for fr in track_frames(predictor, images, camera, config)]
    return recs, time.perf_counter() - t0


def load_sequence(seq: Path):
    """(images, gts, visib, K, size) of a rendered sequence."""
    import cv2

    from keyloc.formats.bop_reader import Dataset

    ds = Dataset(seq, "test")
    frs = [ds.frame(s, i) for s, i in ds.frames()]
    images = [np.ascontiguousarray(cv2.imread(str(f.rgb_path))[:, :, ::-1]) for f in frs]
    gts = [(f.instances[0].R, f.instances[0].t) for f in frs]
    visib = [float(f.instances[0].visib_fract) for f in frs]
    return images, gts, visib, frs[0].K, (images[0].shape[1], images[0].shape[0])


def calibrate_scale(pred, calib, tcfg, scales=(1.0, 2.0, 3.0, 4.5, 6.5)) -> dict:
    """The cov_scale whose filtered mean NEES is 6 on the calibration sequence (another look seed than the
    test sequence): log-log interpolation between the scales tried."""
    from keyloc.track.filter import nees

    images, gts, visib, K, size = calib
    means = []
    for sc in scales:
        cfg = dataclasses.replace(tcfg, filter=dataclasses.replace(tcfg.filter, cov_scale=sc))
        recs, _ = tracked(pred, images, K, size, cfg)
        ne = [nees(g[0], g[1], np.asarray(r["R"]), np.asarray(r["t"]), np.asarray(r["cov6"]))
              for r, g in zip(recs, gts, strict=True) if r["R"] is not None]  # fmt: skip
        means.append(float(np.mean(ne)))
    x, y = np.log(scales), np.log(means)
    order = np.argsort(y)
    chosen = float(np.exp(np.interp(np.log(6.0), y[order], x[order])))
    return {"scales": list(scales), "nees_mean": means, "chosen": chosen}


def scores(poses, covs, gts, visib, pts, diameter, records=None) -> dict:
    from keyloc.track import metrics as M
    from keyloc.track.filter import nees

    seen = [i for i, v in enumerate(visib) if v >= 0.1]
    pairs = [i for i in M.static_pairs(gts)]
    ne = [
        nees(g[0], g[1], p[0], p[1], c)
        for p, c, g in zip(poses, covs, gts, strict=True)
        if p is not None and c is not None
    ]
    ne_seen = [nees(gts[i][0], gts[i][1], poses[i][0], poses[i][1], covs[i]) for i in seen
               if poses[i] is not None and covs[i] is not None]  # fmt: skip
    out = {
        "add_recall": M.add_recall(poses, gts, pts, diameter),
        "add_recall_visible": M.add_recall(poses, gts, pts, diameter, seen),
        "frames_with_pose": int(sum(p is not None for p in poses)),
        "jitter_static_mm": 1e3 * M.jitter(poses, pairs, pts),
        "nees_mean": float(np.mean(ne)) if ne else None,
        "nees_median": float(np.median(ne)) if ne else None,
        "nees_mean_visible": float(np.mean(ne_seen)) if ne_seen else None,
        "add_mean_mm_visible": 1e3 * float(np.mean(np.minimum(M.add_errors(poses, gts, pts)[seen], 1.0))),
    }
    if records is not None:
        out["recovery_frames"] = M.recovery_frames(records, gts, visib, pts, diameter)
        out["statuses"] = {
            s: sum(r["status"] == s for r in records) for s in ("init", "updated", "predicted", "lost")
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="/tmp/demo_run/model.pt")
    ap.add_argument("--keypoints", default="/tmp/demo_run/keypoints_fps.json")
    ap.add_argument("--out", default=str(REPO / "experiments/reports/track"))
    ap.add_argument("--work", default="/tmp/keyloc-track", help="rendered sequences and per-frame tracks")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--blur", type=int, default=1)
    ap.add_argument("--mc", type=int, nargs="+", default=[1, 20])
    ap.add_argument("--cov-scale", type=float, default=1.0)
    ap.add_argument("--cov-floor-deg", type=float, default=0.0)
    ap.add_argument("--cov-floor-mm", type=float, default=0.0)
    ap.add_argument("--q-rot", type=float, default=None)
    ap.add_argument("--q-trans", type=float, default=None)
    ap.add_argument("--no-per-frame", action="store_true")
    ap.add_argument("--calibrate", action="store_true",
                    help="fit cov_scale per t on a calibration sequence (look seed 1) first")  # fmt: skip
    args = ap.parse_args(argv)

    from clients.predictor import PredictConfig, Predictor, load_keypoint_set
    from clients.services import services
    from keyloc.mesh import load_mesh
    from keyloc.score.pose_error import model_diameter
    from keyloc.track import metrics as M
    from keyloc.track.filter import FilterConfig
    from keyloc.track.tracker import TrackConfig

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(args.work)
    seq = render(work, args.keypoints, args.frames, args.blur)
    images, gts, visib, K, size = load_sequence(seq)
    seen = [i for i, v in enumerate(visib) if v >= 0.1]
    calib = (
        load_sequence(render(work, args.keypoints, args.frames, args.blur, 1, "calibration"))
        if args.calibrate
        else None
    )
    pts = load_mesh(MESH, "auto").mesh.vertices
    diameter = model_diameter(pts)
    keypoints = load_keypoint_set(args.keypoints)
    fkw = {k: v for k, v in (("q_rot", args.q_rot), ("q_trans", args.q_trans)) if v is not None}
    fcfg = FilterConfig(cov_scale=args.cov_scale, cov_floor_rad=np.radians(args.cov_floor_deg),
                        cov_floor_m=args.cov_floor_mm / 1e3, **fkw)  # fmt: skip
    tcfg = TrackConfig(fps=30.0, filter=fcfg)
    result: dict = {
        "machine": {
            "cpu": cpu_model(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "threads": os.environ.get("KEYLOC_THREADS"),
        },  # fmt: skip
        "sequence": {
            "frames": len(images),
            "hidden_frames": int(sum(v <= 0 for v in visib)),
            "visible_frames_10pct": int(sum(v >= 0.1 for v in visib)),
        },  # fmt: skip
        "filter": {k: float(v) for k, v in dataclasses.asdict(fcfg).items()},
        "runs": {},
    }
    with services() as (scene_ep, nn_ep):
        for t in args.mc:
            with Predictor(scene_ep, nn_ep, args.model, keypoints, PredictConfig(mc=t)) as pred:
                pred.estimate(images[0], K, size)  # warm-up
                run: dict = {}
                cfg_t = tcfg
                if calib is not None:
                    cal = calibrate_scale(pred, calib, tcfg)
                    result.setdefault("calibration", {})[f"t{t}"] = cal
                    cfg_t = dataclasses.replace(
                        tcfg, filter=dataclasses.replace(tcfg.filter, cov_scale=cal["chosen"])
                    )
                    print(f"t={t}: calibration {cal}", flush=True)
                l0 = load()
                recs, secs = tracked(pred, images, K, size, cfg_t)
                poses = [None if r["R"] is None else (np.asarray(r["R"]), np.asarray(r["t"])) for r in recs]
                covs = [None if r["cov6"] is None else np.asarray(r["cov6"]) for r in recs]
                run["track"] = {**scores(poses, covs, gts, visib, pts, diameter, recs),
                                "frames_per_s": len(images) / secs, "ms_per_frame": 1e3 * secs / len(images),
                                "load_before": l0, "load_after": load(), "cov_scale": cfg_t.filter.cov_scale}  # fmt: skip
                (work / f"track_t{t}.json").write_text(json.dumps(recs))
                if not args.no_per_frame:
                    l0 = load()
                    pposes, pcovs, psecs, pany = per_frame(pred, images, K, size)
                    run["per_frame"] = {**scores(pposes, pcovs, gts, visib, pts, diameter),
                                        "add_recall_any_pose": M.add_recall(pany, gts, pts, diameter),
                                        "add_recall_any_pose_visible": M.add_recall(pany, gts, pts, diameter, seen),
                                        "frames_per_s": len(images) / psecs, "ms_per_frame": 1e3 * psecs / len(images),
                                        "load_before": l0, "load_after": load()}  # fmt: skip
                result["runs"][f"t{t}"] = run
                print(f"t={t}: {json.dumps(run, indent=1)}", flush=True)
    (out / "metrics.json").write_text(json.dumps(result, indent=1))
    write_report(out / "report.md", result)
    print(f"wrote {out}/metrics.json and report.md")
    return 0


def write_report(path: Path, r: dict) -> None:
    m = r["machine"]
    lines = [
        "# keyloc track: issue 30's measurements",
        "",
        "`python experiments/track.py --calibrate --out experiments/reports/track` (docs/guide/track.md)",
        "",
        f"CPU: {m['cpu']} x {m['cpu_count']}, one thread per process; sequence: {r['sequence']}",
        "",
        "| t | run | ADD<0.1d (all) | ADD<0.1d (≥10 % visible) | jitter still (mm) | mean NEES | recovery (frames) | "
        "frames/s | cov_scale | load before → after |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t, run in r["runs"].items():
        for name, s in run.items():
            lines.append(
                f"| {t[1:]} | {name} | {s['add_recall']:.3f} | {s['add_recall_visible']:.3f} | "
                f"{s['jitter_static_mm']:.2f} | {s['nees_mean'] if s['nees_mean'] is None else round(s['nees_mean'], 2)} | "
                f"{s.get('recovery_frames', '')} | {s['frames_per_s']:.1f} | "
                f"{'' if 'cov_scale' not in s else round(s['cov_scale'], 3)} | {s['load_before']} → {s['load_after']} |"
            )
    for t, run in r["runs"].items():
        pf = run.get("per_frame") or {}
        if "add_recall_any_pose" in pf:
            lines.append(
                f"\nt = {t[1:]}: per-frame ADD<0.1d counting every PnP pose (valid or not): "
                f"{pf['add_recall_any_pose']:.3f} (all), {pf['add_recall_any_pose_visible']:.3f} (≥10 % visible)"
            )
    lines += [
        "",
        "track: the tracker's filtered poses (a frame without a pose, while lost, a miss); per_frame: keyloc's "
        "per-frame estimate (localiser + the model's refine pass), a pose counted when its confidence is valid. "
        "frames/s: the loop over decoded images through both services (started beforehand). "
        "Jitter: mean ADD between consecutive poses over the first 2 s (object still, sensor noise only).",
        "",
        f"filter (before the cov_scale fit): {r['filter']}",
        "",
    ]
    if "uncalibrated_run" in r:
        lines += [f"earlier run, {r['uncalibrated_run']}", ""]
    if "earlier_run_same_code_path" in r:
        lines += [f"an earlier run of this configuration (same poses; the frames/s vary with the machine's load): "
                  f"{r['earlier_run_same_code_path']}", ""]  # fmt: skip
    for t, cal in (r.get("calibration") or {}).items():
        lines.append(f"cov_scale calibration {t} (calibration sequence, look seed 1): {cal}")
    lines.append("")
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
