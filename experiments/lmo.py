"""Sim-to-real on real LM-O photos: the thesis's Table 5.10 (Experiment 1) and PK-ROKED's Figs. 3-4
(Experiment 2), trained on renders only, evaluated on the 50 real photos of shared/data/lmo_bop_subset and on 50
held-out renders.

    python -m experiments.lmo exp1 [--budget 8m] [--only obj=9,seeder=fps]      # Table 5.10 pieces
    python -m experiments.lmo exp2 [--budget 10m] [--only net=pk_roked]           # Figs. 3-4 pieces
    python -m experiments.lmo --merge                                             # one report from the pieces
    python -m experiments.lmo --smoke --out DIR                                   # 30 s end-to-end check

Experiment 1: objects ape (1), can (5), duck (9) x seeders surf, random, fps x the default hourglass, each
trained for --budget on renders (randomized real backgrounds, LM-O clutter as distractors, occluders, Kinect-like
degradation), evaluated with PnP "O" (EPnP), "I" (iterative) and RANSAC (RANSAC + EPnP/iterative).
Experiment 2: the duck x ROKED, PK-ROKED, DREAM-style and DREAM with PK (fps keypoints), plus "prior alone" (the
prior pose's projected keypoints and the prior pose itself) and a constant baseline (the mean training location
of each keypoint), with PCK@c (c = 0..20 px) and precision@s of each covariance method, calibrated (scale fitted
on calibration renders) and not, on real and synthetic images.

No ground truth at inference: without a prior the crop comes from the localiser (nn_server.localize, trained
per object on the same renders for --loc-budget); PK networks crop around the prior pose
(keyloc.convert.crop.box_from_pose). The prior model is documented in experiments/lmo_data.py.

Pieces write PIECES/<name>.json (default experiments/reports/lmo/pieces/); --merge writes report.md,
report.json and PNG figures beside them. Models and the render cache live under runs/lmo/ (not committed).
Threads: one per library (KEYLOC_THREADS=1, torch.set_num_threads(1)); the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

from keyloc.render.gl import one_thread_env  # noqa: E402

one_thread_env()
os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np  # noqa: E402
import torch  # noqa: E402  (torch before GL: importing torch after a GL context exists has killed the process)

torch.set_num_threads(1)


def _warm_torch() -> None:
    """Run torch's lazy imports (torch._dynamo through the optimizer, autograd, conv kernels) before any GL
    context exists: importing torch._dynamo after Mesa's EGL is loaded segfaults here (seen in Adam.__init__)."""
    import torch._dynamo  # noqa: F401

    m = torch.nn.Conv2d(3, 2, 3)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    m(torch.zeros(1, 3, 8, 8)).sum().backward()
    opt.step()


_warm_torch()

from experiments import lmo_data as D  # noqa: E402
from keyloc.score.evaluate import clean_json  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
REPORT_DIR = REPO / "experiments" / "reports" / "lmo"
WORK_DIR = REPO / "runs" / "lmo"

PNP_SPECS = {"O": "epnp", "I": "iterative", "RANSAC": "ransac+epnp_iterative"}
COV_METHODS = ("explicit", "heteroscedastic", "moments", "moments_paper")
CROP_INPUT = {"height": 128, "width": 128, "mode": "crop", "crop_pad": 0.05}
CROP_HEATMAP = {"stride": 4, "sigma_px": 4.0}
NETS = {
    # Experiment 1's default hourglass (nn_server/nets/hourglass.py defaults, 64 features: the CPU size)
    "hourglass": {"name": "hourglass", "features": 64, "dropout_p": 0.1},
    # the same hourglass with the cross-entropy + soft-argmax loss (nn_server/localize.py); selectable with
    # --only net=hourglass_ce (not in the default matrix)
    "hourglass_ce": {"name": "hourglass_ce", "features": 64, "dropout_p": 0.1},
    # Experiment 2 (logvar heads so that every covariance method applies); no ImageNet weights here
    "roked": {"name": "roked", "dropout_p": 0.1, "logvar_head": True},
    "pk_roked": {"name": "roked", "dropout_p": 0.1, "logvar_head": True, "prior_channels": True},
    "dream": {"name": "dream", "dropout_p": 0.1, "logvar_head": True},
    "pk_dream": {"name": "dream", "dropout_p": 0.1, "logvar_head": True, "prior_channels": True},
}
TRAIN = {"lr": 1e-3, "batch_size": 8, "warmup_steps": 20, "grad_clip": 10.0}
# crops at inference come from the localiser (or the prior): train on boxes jittered by up to 25 %
GEOMETRIC = {"crop_jitter": 0.25, "rotate_deg": 15.0, "scale": [0.9, 1.1], "translate": 0.05}
# PK-ROKED's list, Kinect-leaning: more noise and blur, no channel shuffle
PHOTOMETRIC = {
    "noise_p": 0.5,
    "dropout_p": 0.3,
    "brightness_contrast_p": 0.6,
    "channel_shuffle_p": 0.0,
    "blur_p": 0.4,
}
EXP1 = {"objs": (1, 5, 9), "seeders": D.SEEDERS, "nets": ("hourglass",), "extra_nets": ("hourglass_ce",)}
EXP2 = {
    "objs": (9,),
    "seeders": ("fps",),
    "nets": ("roked", "pk_roked", "dream", "pk_dream", "prior", "constant"),
}


# ---------------------------------------------------------------------------------------------- options


def parse_minutes(text: str) -> float:
    """'8m' / '90s' / '0.5h' / '8' (minutes) -> minutes."""
    t = text.strip().lower()
    if t.endswith("h"):
        return float(t[:-1]) * 60
    if t.endswith("m"):
        return float(t[:-1])
    if t.endswith("s"):
        return float(t[:-1]) / 60
    return float(t)


def parse_only(text: str | None) -> dict[str, set[str]]:
    """'obj=9,seeder=fps,net=pk' -> {"obj": {"9"}, ...}; obj accepts names (duck) and ids; several values with |."""
    out: dict[str, set[str]] = {}
    if not text:
        return out
    for part in text.split(","):
        if not part.strip():
            continue
        k, _, v = part.partition("=")
        k = k.strip()
        if k not in ("obj", "seeder", "net"):
            raise SystemExit(f"--only: unknown key {k!r} (obj, seeder, net)")
        vals = set()
        for x in v.split("|"):
            x = x.strip()
            if k == "obj" and x in D.OBJECTS:
                x = str(D.OBJECTS[x])
            if k == "net" and x == "pk":
                vals |= {"pk_roked", "pk_dream"}
                continue
            vals.add(x)
        out[k] = vals
    return out


def pieces(exp: str, only: dict[str, set[str]]) -> list[dict]:
    spec = EXP1 if exp == "exp1" else EXP2
    out = []
    for o in spec["objs"]:
        for s in spec["seeders"]:
            nets = spec["nets"] + (spec.get("extra_nets", ()) if "net" in only else ())
            for n in nets:
                if "obj" in only and str(o) not in only["obj"]:
                    continue
                if "seeder" in only and s not in only["seeder"]:
                    continue
                if "net" in only and n not in only["net"]:
                    continue
                out.append({"exp": exp, "obj": o, "seeder": s, "net": n})
    return out


def piece_name(p: dict) -> str:
    return f"{p['exp']}_{D.NAMES.get(p['obj'], p['obj'])}_{p['seeder']}_{p['net']}"


def machine_info() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "load_avg": list(os.getloadavg()),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "python": platform.python_version(),
    }


# ---------------------------------------------------------------------------------------------- building blocks


class Context:
    """What the pieces of one object share: geometry, cache, keypoint layout, real targets, the localiser."""

    def __init__(self, shared: Path, obj_id: int, opts, log) -> None:
        from keyloc.render.renderer import Renderer

        self.shared, self.obj_id, self.opts, self.log = shared, obj_id, opts, log
        self.work = Path(opts.work)
        self.cache = self.work / "cache" / f"obj{obj_id:06d}"
        self.loaded, self.centre, self.radius, self.loc_points = D.object_geometry(shared, obj_id)
        self.renderer = Renderer(640, 480)
        counts = {"train": opts.renders, "held": opts.heldout, "calib": opts.calib}
        info = D.render_cache(shared, obj_id, self.cache, counts, log, self.renderer, seeders=opts.seeders)
        self.render_seconds = info["seconds"]
        self.xyz_all, self.layout = D.points_layout(self.cache)
        self.train = D.load_cache(self.cache, "train", opts.renders)
        self.held = D.load_cache(self.cache, "held", opts.heldout)
        self.calib = D.load_cache(self.cache, "calib", opts.calib)
        self.real = D.real_targets(shared, obj_id, self.xyz_all, self.renderer, limit=opts.real_limit)
        for f in self.real:  # vis 4 "unknown" (nothing annotated hides it) counts as visible for PCK-visible
            f.vis = np.where(f.vis == 4, 3, f.vis)
        self.object_model = self._object_model()
        self._localizer = None

    def close(self) -> None:
        self.renderer.close()

    def _object_model(self):
        from clients.cmd_evaluate import load_object
        from keyloc.formats.bop_reader import Dataset

        ds = Dataset(D.lmo_root(self.shared), "test")
        return load_object(ds, self.obj_id, None, np.zeros((0, 3)))

    def kp(self, seeder: str) -> tuple[np.ndarray, np.ndarray]:
        idx = np.asarray(self.layout[seeder])
        return idx, self.xyz_all[idx]

    def sphere_box(self, K, R, t) -> np.ndarray:
        from keyloc.convert.crop import box_from_pose

        return box_from_pose(K, R, t, self.centre, self.radius)

    # -- localiser (one per object, shared by every non-PK piece)

    def localizer(self):
        from nn_server.localize import make_localizer, train_for
        from nn_server.trainer import Sample, Trainer

        if self._localizer is not None:
            return self._localizer
        path = self.work / "models" / f"obj{self.obj_id:06d}_localizer_ce.pt"
        if path.exists() and not self.opts.retrain:
            self._localizer = Trainer.from_checkpoint(path)
            self.loc_train = json.loads(path.with_suffix(".json").read_text())
            return self._localizer
        tr = make_localizer(
            {
                "geometric": {"rotate_deg": 10.0, "scale": [0.8, 1.25], "translate": 0.1},
                "photometric": PHOTOMETRIC,
            },
            seed=0,
        )
        if self.opts.smoke:
            tr = make_localizer({"batch_size": 2}, seed=0)
        loc_idx = np.asarray(self.layout["loc"])

        def draw(rng, bs):
            fs = [self.train[int(i)] for i in rng.integers(0, len(self.train), bs)]
            return [Sample(D.kinect_like(f.rgb(), rng), f.uv[loc_idx], f.vis[loc_idx]) for f in fs]

        self.log(f"  localiser {D.NAMES.get(self.obj_id)}: training {self.opts.loc_budget_s:.0f} s")
        info = train_for(tr, draw, self.opts.loc_budget_s, seed=1)
        path.parent.mkdir(parents=True, exist_ok=True)
        tr.save(path)
        info.pop("history", None)
        path.with_suffix(".json").write_text(json.dumps(info))
        self.loc_train = info
        self._localizer = tr
        return tr

    def localize(self, f: D.Frame):
        from nn_server.localize import localize

        return localize(self.localizer(), f.rgb(), f.K, self.loc_points, self.radius)


def train_keypoint_net(ctx: Context, net: str, seeder: str, budget_s: float, log) -> tuple[object, dict]:
    """Train (or load) the keypoint network of one piece; returns (trainer, training info)."""
    from keyloc.camera import project
    from nn_server.localize import train_for
    from nn_server.trainer import InputConfig, Sample, TrainConfig, Trainer

    idx, xyz = ctx.kp(seeder)
    tag = f"obj{ctx.obj_id:06d}_{seeder}_{net}"
    path = Path(ctx.opts.work) / "models" / f"{tag}.pt"
    if path.exists() and not ctx.opts.retrain:
        return Trainer.from_checkpoint(path), json.loads(path.with_suffix(".json").read_text())
    mc = dict(NETS[net], num_keypoints=len(idx))
    inp = dict(CROP_INPUT)
    tc = dict(TRAIN, geometric=GEOMETRIC, photometric=PHOTOMETRIC, seed=0)
    if ctx.opts.smoke:
        mc = {"name": "hourglass", "features": 16, "depth": 2, "dropout_p": 0.1, "num_keypoints": len(idx)}
        mc["prior_channels"] = net.startswith("pk_")
        inp.update(height=64, width=64)
        tc["batch_size"] = 2
    ks_sha = json.loads((ctx.cache / "keypoints" / f"{seeder}.json").read_text())["sha256"]
    tr = Trainer(mc, InputConfig.from_dict(inp), None, TrainConfig.from_dict(tc), ks_sha)
    if not ctx.opts.smoke:
        from nn_server.heatmaps import HeatmapSpec

        tr.heatmap = HeatmapSpec.from_dict(CROP_HEATMAP)
    pk = tr.model.uses_priors

    def draw(rng, bs):
        out = []
        for i in rng.integers(0, len(ctx.train), bs):
            f = ctx.train[int(i)]
            if pk:
                puv, pz = project(xyz, f.K, f.prior_R, f.prior_t)
                box = ctx.sphere_box(f.K, f.prior_R, f.prior_t)
                out.append(Sample(D.kinect_like(f.rgb(), rng), f.uv[idx], f.vis[idx], puv, pz > 0, box))
            else:
                box = ctx.sphere_box(f.K, f.R, f.t)
                out.append(Sample(D.kinect_like(f.rgb(), rng), f.uv[idx], f.vis[idx], None, None, box))
        return out

    log(f"  train {tag}: {budget_s:.0f} s")
    info = train_for(tr, draw, budget_s, seed=2, log=None)
    path.parent.mkdir(parents=True, exist_ok=True)
    tr.save(path)
    path.with_suffix(".json").write_text(json.dumps(info))
    return tr, info


def _input(ctx: Context, tr, f: D.Frame, xyz: np.ndarray, oracle: bool = False):
    """(Prepared, x, localisation) of a frame at inference: PK nets crop around the prior, others around the
    localiser's box. oracle=True crops a non-PK net around the GT pose's sphere box instead: a labelled
    diagnostic (it separates the keypoint network's error from the localiser's), never a reported method."""
    from keyloc.camera import project
    from nn_server.trainer import Sample

    k = len(xyz)
    if tr.model.uses_priors:
        puv, pz = project(xyz, f.K, f.prior_R, f.prior_t)
        s = Sample(
            f.rgb(),
            np.zeros((k, 2)),
            np.zeros(k, int),
            puv,
            pz > 0,
            ctx.sphere_box(f.K, f.prior_R, f.prior_t),
        )
        loc = None
    elif oracle:
        loc = None
        s = Sample(f.rgb(), np.zeros((k, 2)), np.zeros(k, int), None, None, ctx.sphere_box(f.K, f.R, f.t))
    else:
        loc = ctx.localize(f)
        s = Sample(f.rgb(), np.zeros((k, 2)), np.zeros(k, int), None, None, loc.box)
    prep = tr.prepare(s, train=False)
    return prep, tr.input_tensor([prep]), loc


def predict_frame(
    ctx: Context, tr, f: D.Frame, xyz: np.ndarray, mc: int, seed: int, calibration, oracle: bool = False
) -> dict:
    """Keypoints (image px), score and covariances {method: (uncal, cal)} of one frame; crop covariances are
    carried to the image by covariance.to_image_frame."""
    from nn_server.trainer import scale_offset
    from nn_server.uncertainty.covariance import to_image_frame
    from nn_server.uncertainty.predict import raw_covariances, run_passes

    prep, x, loc = _input(ctx, tr, f, xyz, oracle)
    arrays = run_passes(tr.model, x, tr.heatmap, mc, seed)
    scale, offset = scale_offset(prep.A)
    k = len(xyz)
    uv, _ = to_image_frame(arrays.uv, np.zeros((k, 2, 2)), scale, offset)
    covs = {}
    for m in COV_METHODS:
        if m == "heteroscedastic" and arrays.sigma2 is None:
            continue
        obs = calibration.obs_var_px2 if calibration is not None else None
        if m == "explicit" and obs is None:
            continue
        c = raw_covariances(arrays, m, obs)
        _, c_img = to_image_frame(arrays.uv, c, scale, offset)
        kcal = calibration.scales.get(m, 1.0) if calibration is not None else 1.0
        covs[m] = (c_img, c_img * kcal)
    return {"uv": uv, "score": arrays.score, "covs": covs, "loc": loc, "arrays": arrays, "prep": prep}


def calibrate(ctx: Context, tr, xyz: np.ndarray, idx: np.ndarray, mc: int):
    """Covariance scales fitted on the calibration renders (visible keypoints; nn_server's calibration)."""
    from nn_server.uncertainty.calibration import fit_calibration

    frames = []
    for f in ctx.calib:
        prep, x, _ = _input(ctx, tr, f, xyz)
        # GT only scores the calibration split; the crop came from the localiser / prior above
        uv_in = prep.A[:, :2] @ f.uv[idx].T + prep.A[:, 2:3]
        vis = (f.vis[idx] == 3) & (uv_in.T[:, 0] >= 0) & (uv_in.T[:, 0] < x.shape[-1]) & (uv_in.T[:, 1] >= 0)
        vis &= uv_in.T[:, 1] < x.shape[-2]
        frames.append((x, uv_in.T, vis))
    if not any(v.any() for _, _, v in frames):
        return None
    return fit_calibration(tr.model, frames, tr.heatmap, t=mc, seed=7)


# ---------------------------------------------------------------------------------------------- evaluation


def _scene_gt(frames: list[D.Frame], obj_id: int):
    from keyloc.score.recall import BopScene, GtInstance

    scenes: dict[int, BopScene] = {}
    targets = []
    for f in frames:
        s = scenes.setdefault(f.key[0], BopScene(gt={}, K={}, width=640, height=480))
        s.gt[f.key[1]] = [GtInstance(obj_id, f.R, f.t, f.visib_fract)]
        s.K[f.key[1]] = f.K
        targets.append({"scene_id": f.key[0], "im_id": f.key[1], "obj_id": obj_id, "inst_count": 1})
    return scenes, targets


def _records(ctx, frames, preds, xyz, idx, spec_text, cov_method=None):
    from keyloc.camera import project
    from keyloc.convert import estimate as E
    from keyloc.score.evaluate import TargetRecord

    # the hourglass's keypoints are all given to PnP (no score or on-image selection), as the thesis did
    config = E.EstimateConfig(E.PnPSpec.parse(spec_text), min_score=-np.inf)
    recs = []
    for f, p in zip(frames, preds):
        uv_gt, _ = project(xyz, f.K, f.R, f.t)
        t0 = time.perf_counter()
        if "pose" in p:  # the prior alone: its own pose
            pose = p["pose"]
        else:
            try:
                est = E.estimate(lambda box, p=p: p, E.solve_in_process(xyz, f.K), xyz, f.K, None, config)
                pose = est["pose"]
            except Exception as e:  # noqa: BLE001 - a failed PnP is a miss, reported in notes
                pose = {"success": False, "notes": [str(e)]}
        cov = p["covs"][cov_method][1] if cov_method and cov_method in p.get("covs", {}) else p["cov"]
        recs.append(
            TargetRecord(
                f.key[0],
                f.key[1],
                ctx.obj_id,
                0,
                f.K,
                640,
                480,
                f.R,
                f.t,
                uv_gt,
                f.vis[idx],
                f.bbox_obj,
                f.px_count_all,
                p["uv"],
                cov,
                p["score"],
                np.ones(len(xyz), bool),
                pose,
                time.perf_counter() - t0 + p.get("time_s", 0.0),
            )
        )
    return recs


def _metrics(ctx, frames, preds, xyz, idx, label) -> dict:
    from keyloc.score.evaluate import ObjectModel, Run, aggregate

    scenes, targets = _scene_gt(frames, ctx.obj_id)
    om = ctx.object_model
    obj = ObjectModel(om.model, om.symmetric, xyz, om.faces_for_iou, om.vertices_for_iou)
    out = {}
    for name, spec in PNP_SPECS.items():
        if preds and "pose" in preds[0] and name != "O":
            continue  # the prior's pose does not depend on a PnP method
        run = Run(f"{label} {name}", {"pnp": spec})
        run.records = _records(ctx, frames, preds, xyz, idx, spec)
        agg = aggregate(run, {ctx.obj_id: obj}, targets, scenes)["aggregate"]
        out[name if "pose" not in preds[0] else "prior"] = slim(agg)
    return out


def slim(agg: dict) -> dict:
    """The aggregate numbers the report uses."""
    e = agg["errors"]
    kp = agg["keypoints"]
    return {
        "n_targets": agg["n_targets"],
        "success_rate": agg["success_rate"],
        "re_deg": e["re_deg"]["median"],
        "te_m": e["te_m"]["median"],
        "re_deg_mean": e["re_deg"]["mean"],
        "te_m_mean": e["te_m"]["mean"],
        "rperr_px": e["rperr_px"]["median"],
        "iou": e["iou"]["mean"],
        "oks": agg["oks_mean"],
        "pck": kp["pck_bbox005"],
        "pck_visible": kp["pck_bbox005_visible"],
        "ap50": agg["ap50"],
        "add_0.1d": agg["recall"]["ad_0.1d"],
        "adi_0.1d": agg["recall"]["adi_0.1d"],
        "bop_ar_mspd": (agg.get("bop19") or {}).get("ar_mspd"),
        "bop_ar_mssd": (agg.get("bop19") or {}).get("ar_mssd"),
        "pck_at_c": kp["pck_at_c"],
    }


def precision_table(frames, preds, xyz, idx) -> dict:
    """precision@s (chi2 reading, 1 - exp(-s²/2) ideal) per covariance method, uncalibrated and calibrated,
    over in-frame keypoints; and over visible ones (what calibration fits)."""
    from keyloc.camera import project
    from keyloc.score import keypoint_error as ke

    uv_g = np.stack([project(xyz, f.K, f.R, f.t)[0] for f in frames])
    uv_p = np.stack([p["uv"] for p in preds])
    vis = np.stack([f.vis[idx] for f in frames])
    out = {"s": ke.PRECISION_S.tolist(), "ideal": ke.ideal_precision_chi2(ke.PRECISION_S).tolist()}
    for m in preds[0]["covs"]:
        for j, tag in ((0, "uncal"), (1, "cal")):
            cov = np.stack([p["covs"][m][j] for p in preds])
            out[f"{m}_{tag}"] = ke.precision_at_s(uv_p, cov, uv_g, 640, 480, variant="chi2").tolist()
            uv_gv = np.where((vis == 3)[..., None], uv_g, -1e6)  # non-visible GT moved out of frame
            out[f"{m}_{tag}_visible"] = ke.precision_at_s(uv_p, cov, uv_gv, 640, 480, variant="chi2").tolist()
    return out


def localizer_stats(ctx, frames, preds) -> dict | None:
    from keyloc.convert.crop import box_iou, centre_distance_ratio

    locs = [p["loc"] for p in preds if p.get("loc") is not None]
    if not locs:
        return None
    ious, cds = [], []
    for f, p in zip(frames, preds):
        gt = ctx.sphere_box(f.K, f.R, f.t)
        ious.append(box_iou(p["loc"].box, gt))
        cds.append(centre_distance_ratio(p["loc"].box, gt))
    ious, cds = np.array(ious), np.array(cds)
    return {
        "box_iou_median": float(np.median(ious)),
        "box_iou_ge_0.5": float((ious >= 0.5).mean()),
        "centre_within_half_box": float((cds <= 1.0).mean()),
        "from_pose": float(np.mean([p["loc"].source == "pose" for p in preds])),
    }


def evaluate_net(ctx, tr, seeder, calibration, mc, log) -> dict:
    idx, xyz = ctx.kp(seeder)
    out = {}
    splits = [("real", ctx.real, False), ("synthetic", ctx.held, False)]
    if not tr.model.uses_priors and not ctx.opts.smoke:
        # diagnostic: the same network on GT-box crops of the real photos (labelled; see _input)
        splits.append(("real_oracle_crop", ctx.real, True))
    for split, frames, oracle in splits:
        t0 = time.perf_counter()
        preds = []
        for i, f in enumerate(frames):
            t1 = time.perf_counter()
            p = predict_frame(ctx, tr, f, xyz, mc, 1000 + i, calibration, oracle)
            p["time_s"] = time.perf_counter() - t1
            p["cov"] = p["covs"]["moments"][1]
            preds.append(p)
        out[split] = {
            "pnp": _metrics(ctx, frames, preds, xyz, idx, split),
            "precision_at_s": precision_table(frames, preds, xyz, idx),
            "localizer": localizer_stats(ctx, frames, preds),
            "seconds": time.perf_counter() - t0,
        }
        log(f"  eval {split}: {len(frames)} frames, {out[split]['seconds']:.0f} s")
    return out


def evaluate_baseline(ctx, kind: str, seeder: str) -> dict:
    """ "prior": keypoints projected with the prior pose, pose = the prior; "constant": each keypoint's mean
    in-image location over the training renders, pose by PnP."""
    from keyloc.camera import project

    idx, xyz = ctx.kp(seeder)
    k = len(idx)
    out = {}
    if kind == "constant":
        s, c = np.zeros((k, 2)), np.zeros(k)
        for f in ctx.train:
            ok = f.vis[idx] != 0
            s[ok] += f.uv[idx][ok]
            c[ok] += 1
        const = s / np.maximum(c, 1)[:, None]
    for split, frames in (("real", ctx.real), ("synthetic", ctx.held)):
        preds = []
        for f in frames:
            if kind == "prior":
                uv, _ = project(xyz, f.K, f.prior_R, f.prior_t)
                pose = {"R": f.prior_R.tolist(), "t": f.prior_t.tolist(), "method": "prior", "success": True}
                preds.append(
                    {"uv": uv, "score": np.ones(k), "cov": np.tile(np.eye(2), (k, 1, 1)), "pose": pose}
                )
            else:
                preds.append({"uv": const.copy(), "score": np.ones(k), "cov": np.tile(np.eye(2), (k, 1, 1))})
        out[split] = {"pnp": _metrics(ctx, frames, preds, xyz, idx, split)}
    return out


# ---------------------------------------------------------------------------------------------- pieces


def run_piece(ctx: Context, p: dict, opts, log) -> dict:
    t0 = time.perf_counter()
    res: dict = {
        "piece": piece_name(p),
        **p,
        "obj_name": D.NAMES.get(p["obj"]),
        "budget_min": opts.budget_min,
        "loc_budget_s": opts.loc_budget_s,
        "renders": {"train": len(ctx.train), "held": len(ctx.held), "calib": len(ctx.calib)},
        "n_real": len(ctx.real),
        "mc": opts.mc,
        "machine": machine_info(),
        "smoke": bool(opts.smoke),
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if p["net"] in ("prior", "constant"):
        res["eval"] = evaluate_baseline(ctx, p["net"], p["seeder"])
    else:
        if not p["net"].startswith("pk_"):
            ctx.localizer()
            res["localizer_train"] = ctx.loc_train
        tr, info = train_keypoint_net(ctx, p["net"], p["seeder"], opts.budget_s, log)
        info = {k: v for k, v in info.items() if k != "history"}
        res["train"] = {**info, "model_config": dict(NETS[p["net"]]) if not opts.smoke else "smoke"}
        idx, xyz = ctx.kp(p["seeder"])
        cal = calibrate(ctx, tr, xyz, idx, opts.mc)
        res["calibration"] = cal.to_dict() if cal is not None else None
        res["eval"] = evaluate_net(ctx, tr, p["seeder"], cal, opts.mc, log)
    res["seconds"] = time.perf_counter() - t0
    return res


def run_pieces(opts, plist: list[dict], log=print) -> list[Path]:
    shared = D.find_shared_data()
    if shared is None:
        raise SystemExit("shared/data with lmo_bop_subset not found (set KEYLOC_SHARED_DATA)")
    out_dir = Path(opts.pieces)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    by_obj: dict[int, list[dict]] = {}
    for p in plist:
        by_obj.setdefault(p["obj"], []).append(p)
    for obj, ps in by_obj.items():
        log(f"object {D.NAMES.get(obj)} ({obj}): {len(ps)} piece(s)")
        ctx = Context(shared, obj, opts, log)
        try:
            for p in ps:
                log(f"piece {piece_name(p)}")
                r = run_piece(ctx, p, opts, log)
                r["render_seconds"] = ctx.render_seconds
                path = out_dir / f"{piece_name(p)}.json"
                path.write_text(json.dumps(clean_json(r), indent=1))
                written.append(path)
                log(f"  wrote {path}")
        finally:
            ctx.close()
    return written


# ---------------------------------------------------------------------------------------------- merge


def _f(v, scale=1.0, d=2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v * scale:.{d}f}"


def table_row(m: dict | None) -> list[str]:
    if not m:
        return ["–"] * 9
    return [
        _f(m["re_deg"], 1, 1),
        _f(m["te_m"], 100, 1),
        _f(m["rperr_px"], 1, 1),
        _f(m["iou"]),
        _f(m["oks"]),
        _f(m["pck"]),
        _f(m["pck_visible"]),
        _f((m["ap50"] or {}).get("oks")),
        _f(m["add_0.1d"]),
    ]


COLS = ["RE°", "TE cm", "RPErr px", "IoU", "OKS", "PCK", "PCK vis", "AP0.5", "ADD(-S)"]


def merge(pieces_dir: Path, out_dir: Path) -> list[Path]:
    """report.md, report.json and figures from every piece JSON in pieces_dir."""
    rs = [json.loads(p.read_text()) for p in sorted(Path(pieces_dir).glob("*.json"))]
    out_dir.mkdir(parents=True, exist_ok=True)
    md = ["# keyloc on real LM-O photos: sim-to-real report", ""]
    md += [
        "Trained on renders only (randomized real backgrounds, LM-O clutter, occluders, Kinect-like degradation); "
        "evaluated on the real photos of shared/data/lmo_bop_subset (BOP'19 targets) and on held-out renders. "
        "Medians for RE/TE/RPErr, means for IoU/OKS; PCK at 0.05 of the bbox diagonal (in-frame; and visible); "
        "AP0.5 over OKS with the mean heatmap score as confidence; ADD(-S) = recall at 0.1 d.",
        "",
    ]
    machines = {json.dumps(r["machine"]["cpu"]) + f" x{r['machine']['cpu_count']}" for r in rs}
    md.append(f"Machine(s): {', '.join(sorted(machines))}. Pieces: {len(rs)}.")
    md.append("")
    md.append("What the numbers mean, where keyloc falls short and why: docs/guide/sim2real.md.")
    md.append("")
    exp1 = [r for r in rs if r["exp"] == "exp1"]
    exp2 = [r for r in rs if r["exp"] == "exp2"]
    if exp1:
        md += ["## Experiment 1: thesis Table 5.10 on LM-O (default hourglass)", ""]
        hdr = ["object", "seeder", "net", "PnP"] + [f"{c} real" for c in COLS] + [f"{c} syn" for c in COLS]
        md += ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
        for r in sorted(exp1, key=lambda r: (r["obj"], r["seeder"], r["net"])):
            for pnp in PNP_SPECS:
                real = r["eval"]["real"]["pnp"].get(pnp)
                syn = r["eval"]["synthetic"]["pnp"].get(pnp)
                md.append(
                    "| "
                    + " | ".join(
                        [r["obj_name"], r["seeder"], r["net"], pnp] + table_row(real) + table_row(syn)
                    )
                    + " |"
                )
        md += ["", "Budgets and localiser:", ""]
        for r in sorted(exp1, key=lambda r: (r["obj"], r["seeder"])):
            md.append(_budget_line(r))
        md.append("")
    if exp2:
        md += ["## Experiment 2: PK-ROKED Figs. 3-4 on LM-O (duck)", ""]
        hdr = ["network", "PnP"] + [f"{c} real" for c in COLS] + [f"{c} syn" for c in COLS]
        md += ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
        for r in exp2:
            for pnp, real in r["eval"]["real"]["pnp"].items():
                syn = r["eval"]["synthetic"]["pnp"].get(pnp)
                md.append("| " + " | ".join([r["net"], pnp] + table_row(real) + table_row(syn)) + " |")
        md += ["", "Budgets:", ""]
        for r in exp2:
            md.append(_budget_line(r))
        md += [
            "",
            "Covariance calibration (precision@s, chi2 reading; ideal 0.393 / 0.865 / 0.989 at s = 1 / 2 / 3):",
            "",
        ]
        md += ["| network | data | method | s=1 | s=2 | s=3 |", "|---|---|---|---|---|---|"]
        for r in exp2:
            for split in ("real", "synthetic"):
                pr = r["eval"][split].get("precision_at_s")
                if not pr:
                    continue
                s = np.array(pr["s"])
                ii = [int(np.argmin(abs(s - v))) for v in (1, 2, 3)]
                for key in sorted(k for k in pr if k not in ("s", "ideal") and not k.endswith("_visible")):
                    md.append(
                        f"| {r['net']} | {split} | {key} | "
                        + " | ".join(_f(pr[key][i], 1, 3) for i in ii)
                        + " |"
                    )
        md.append("")
    figs = write_figures(out_dir, exp1, exp2)
    md += ["## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figs] + [""]
    report = out_dir / "report.md"
    report.write_text("\n".join(md))
    js = out_dir / "report.json"
    js.write_text(json.dumps({"pieces": rs}, indent=1))
    return [report, js, *figs]


def _budget_line(r: dict) -> str:
    tr = r.get("train") or {}
    loc = (r["eval"]["real"].get("localizer") or {}) if "eval" in r else {}
    s = (
        f"- {r['piece']}: budget {r['budget_min']:g} min"
        + (f", {tr.get('steps')} steps in {tr.get('seconds', 0):.0f} s" if tr else " (no training)")
        + f", renders {r['renders']}, real targets {r['n_real']}, MC t={r['mc']}, load {r['machine']['load_avg'][0]:.1f}"
    )
    if loc:
        s += (
            f"; localiser on real: box IoU median {loc['box_iou_median']:.2f}, IoU≥0.5 {loc['box_iou_ge_0.5']:.2f},"
            f" centre inside {loc['centre_within_half_box']:.2f}"
        )
    orc = r.get("eval", {}).get("real_oracle_crop")
    if orc:
        m = orc["pnp"]["RANSAC"]
        pc = m["pck_at_c"]["pck"] or [None] * 21
        s += (
            f"; diagnostic, same net on GT-box crops of the real photos: PCK {_f(m['pck'])},"
            f" PCK@10px {_f(pc[10])}, ADD(-S) {_f(m['add_0.1d'])}"
        )
    if r.get("smoke"):
        s += " (SMOKE: numbers meaningless)"
    return s


def write_figures(out_dir: Path, exp1: list[dict], exp2: list[dict]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []

    def style(ax, title: str, xlabel: str, ymax: float, legend_size: int) -> None:
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.set_ylim(0, ymax)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=legend_size)

    def save(fig, name: str) -> None:
        p = out_dir / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        figs.append(p)

    if exp2:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, split in zip(axes, ("real", "synthetic")):
            for r in exp2:
                pnp = r["eval"][split]["pnp"]
                m = pnp.get("O") or pnp.get("prior")
                pc = m["pck_at_c"]
                if pc["pck"] is not None:
                    ax.plot(pc["c_px"], pc["pck"], label=r["net"])
            style(ax, f"PCK@c, {split} (Fig. 3)", "c (px)", 1, 7)
        save(fig, "fig3_pck_at_c.png")
        nets = [r for r in exp2 if r["eval"]["real"].get("precision_at_s")]
        if nets:
            fig, axes = plt.subplots(len(nets), 2, figsize=(10, 3.6 * len(nets)), squeeze=False)
            for row, r in zip(axes, nets):
                for ax, split in zip(row, ("real", "synthetic")):
                    pr = r["eval"][split]["precision_at_s"]
                    ax.plot(pr["s"], pr["ideal"], "k--", label="ideal 1-exp(-s²/2)")
                    for key in sorted(
                        k for k in pr if k not in ("s", "ideal") and not k.endswith("_visible")
                    ):
                        ax.plot(pr["s"], pr[key], ":" if key.endswith("uncal") else "-", label=key)
                    style(ax, f"{r['net']}: precision@s, {split} (Fig. 4)", "s", 1.02, 6)
            save(fig, "fig4_precision_at_s.png")
    if exp1:
        fig, ax = plt.subplots(figsize=(7, 4))
        labels, real, syn = [], [], []
        for r in sorted(exp1, key=lambda r: (r["obj"], r["seeder"])):
            labels.append(f"{r['obj_name']}/{r['seeder']}/{r['net']}")
            real.append(r["eval"]["real"]["pnp"]["RANSAC"]["pck"] or 0)
            syn.append(r["eval"]["synthetic"]["pnp"]["RANSAC"]["pck"] or 0)
        x = np.arange(len(labels))
        ax.bar(x - 0.2, real, 0.4, label="real")
        ax.bar(x + 0.2, syn, 0.4, label="synthetic")
        ax.set_xticks(x, labels, rotation=30, fontsize=8)
        ax.set_ylabel("PCK (0.05 diag)")
        ax.set_ylim(0, 1)
        ax.legend()
        ax.set_title("Experiment 1: PCK, real vs synthetic")
        save(fig, "exp1_pck.png")
    return figs


# ---------------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.lmo",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "experiment", nargs="?", choices=("exp1", "exp2"), help="which experiment's pieces to run"
    )
    ap.add_argument("--budget", default=None, help="training budget per network (default 8m exp1, 10m exp2)")
    ap.add_argument("--loc-budget", default=None, help="localiser training budget per object (default 4m)")
    ap.add_argument("--only", default=None, help="pieces, e.g. obj=9,seeder=fps,net=pk (values joined by |)")
    ap.add_argument("--renders", type=int, default=400, help="training renders per object (default 400)")
    ap.add_argument("--heldout", type=int, default=50)
    ap.add_argument("--calib", type=int, default=30)
    ap.add_argument("--real-limit", type=int, default=None, help="evaluate only the first N real targets")
    ap.add_argument("--mc", type=int, default=10, help="MC-dropout passes (default 10)")
    ap.add_argument("--merge", action="store_true", help="build report.md/json/png from the pieces")
    ap.add_argument("--smoke", action="store_true", help="30 s end-to-end run with tiny everything")
    ap.add_argument("--retrain", action="store_true", help="ignore saved models of the pieces")
    ap.add_argument("--pieces", default=str(REPORT_DIR / "pieces"), help="piece JSON folder")
    ap.add_argument("--out", default=str(REPORT_DIR), help="report folder (--merge)")
    ap.add_argument("--work", default=str(WORK_DIR), help="render cache and models (default runs/lmo)")
    return ap


def main(argv: list[str] | None = None) -> int:
    opts = build_parser().parse_args(argv)
    if opts.smoke:
        out = Path(opts.out)
        opts.pieces = str(out / "pieces")
        opts.work = str(out / "work")
        opts.renders, opts.heldout, opts.calib, opts.real_limit, opts.mc = 2, 2, 1, 2, 2
        opts.budget_min, opts.loc_budget_s = 2 / 60, 2.0
        opts.budget_s = 2.0
        opts.seeders = ("fps",)
        plist = [
            {"exp": "exp1", "obj": 9, "seeder": "fps", "net": "hourglass"},
            {"exp": "exp2", "obj": 9, "seeder": "fps", "net": "pk_roked"},
            {"exp": "exp2", "obj": 9, "seeder": "fps", "net": "prior"},
        ]
        run_pieces(opts, plist)
        for p in merge(Path(opts.pieces), out):
            print(f"wrote {p}")
        return 0
    if opts.merge and not opts.experiment:
        for p in merge(Path(opts.pieces), Path(opts.out)):
            print(f"wrote {p}")
        return 0
    if not opts.experiment:
        build_parser().print_help()
        return 2
    opts.budget_min = parse_minutes(opts.budget or ("8m" if opts.experiment == "exp1" else "10m"))
    opts.budget_s = 60.0 * opts.budget_min
    opts.loc_budget_s = 60.0 * parse_minutes(opts.loc_budget or "4m")
    opts.seeders = D.SEEDERS
    plist = pieces(opts.experiment, parse_only(opts.only))
    if not plist:
        raise SystemExit("--only selects no piece")
    for p in run_pieces(opts, plist):
        print(f"wrote {p}")
    if opts.merge:
        for p in merge(Path(opts.pieces), Path(opts.out)):
            print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
