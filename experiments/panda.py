"""PK-ROKED's and DREAM's setting on the Franka Panda, synthetic only: ROKED vs PK-ROKED vs DREAM-style vs DREAM
with PK, trained on renders for the same budget and scored on held-out renders.

No real Panda photos are available here (DREAM's real sets are downloaded from NVIDIA's servers and are in no
repository; shared/data/franka_panda/PROVENANCE.md), so every number is on synthetic frames.

    python experiments/panda.py --budget 10m --out experiments/reports/panda        # everything, then the report
    python experiments/panda.py --only data --out DIR                               # pieces ...
    python experiments/panda.py --only net=pk --budget 10m --out DIR                #   (net=roked,pk,dream,dream_pk)
    python experiments/panda.py --merge --out DIR                                   # ... and the report
    python experiments/panda.py --smoke --out /tmp/x                                # ~30 s end to end (a test)

Data: randomized frames of the URDF (keyloc/control/robot_generate.py): joints uniform within the limits,
camera 1.2-2.2 m around the base, procedural backgrounds, lights, distractors and occluders, collision meshes;
rendered at 320x240 and fed to the networks at 128x96 (full image). Keypoints: DREAM's Panda set (7 joint
origins). The FK prior of each frame comes from the error model below (measured joints and calibration error);
PK networks see it as prior heatmap channels, in training and at test time.

Scored (test split): PCK@c for c = 0..20 px and DREAM's keypoint AUC (image px of the 320x240 frame; DREAM's
20 px threshold was meant for 640x480, so it is twice as strict here); precision@s of the covariance methods
(moments, moments_paper, explicit; calibrated on the val split), of the FK prior's first-order covariance and of
the fusion (detection x prior, per keypoint); the camera-to-robot pose by PnP (sqpnp) from the detections and
the measured joints' FK, scored by DREAM's ADD AUC (0-10 cm) over the joint origins.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from keyloc.render.gl import default_platform  # noqa: E402

default_platform()
os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np  # noqa: E402

from keyloc.pixels import MM_PER_M, on_image  # noqa: E402

NETS = {
    "roked": {"name": "roked", "prior_channels": False},
    "pk_roked": {"name": "roked", "prior_channels": True},
    "dream": {"name": "dream", "prior_channels": False},
    "dream_pk": {"name": "dream", "prior_channels": True},
}
ALIASES = {"pk": "pk_roked", "pkroked": "pk_roked", "dreampk": "dream_pk", "dream_w_pk": "dream_pk"}
LABELS = {"roked": "ROKED", "pk_roked": "PK-ROKED", "dream": "DREAM-style", "dream_pk": "DREAM w/ PK"}
COV_METHODS = ("moments", "moments_paper", "explicit")
S_CURVE = np.round(np.arange(0, 15) * 0.25, 2)  # precision@s, s = 0..3.5


@dataclass
class Setup:
    """Sizes of one run (the default and the smoke one)."""

    n_train: int = 400
    n_val: int = 60
    n_test: int = 100
    width: int = 320
    height: int = 240
    focal: float = 300.0
    in_h: int = 96
    in_w: int = 128
    batch: int = 4
    lr: float = 1e-3
    mc_t: int = 8
    max_steps: int = 100000
    # the FK prior's error model (larger than the generator's default so that the prior is a few px off)
    sigma_q: float = 0.02
    sigma_R_deg: float = 1.0
    sigma_t_m: float = 0.01
    seed: int = 0


SMOKE = Setup(n_train=6, n_val=3, n_test=3, width=128, height=96, focal=120.0, in_h=48, in_w=64, batch=2,
              mc_t=2, max_steps=2)  # fmt: skip


def parse_budget(text: str) -> float:
    """'10m', '90s', '1.5h' or plain seconds -> seconds."""
    t = text.strip().lower()
    mult = {"s": 1, "m": 60, "h": 3600}.get(t[-1:], None)
    return float(t[:-1]) * mult if mult else float(t)


def _robot():
    from keyloc.generate.robot_keypoints import joint_origin_keypoints
    from keyloc.robot import load_robot

    data = REPO.parent / "shared" / "data"
    if not (data / "franka_panda").is_dir():
        data = Path(os.environ.get("KEYLOC_SHARED_DATA", REPO / "shared" / "data"))
    robot = load_robot(data / "franka_panda" / "urdf" / "panda.urdf")
    return robot, joint_origin_keypoints(robot, "panda_hand")


def gen_config(s: Setup):
    from keyloc.control.robot_generate import RobotGenerateConfig

    return RobotGenerateConfig(
        width=s.width, height=s.height, fx=s.focal, fy=s.focal, cx=(s.width - 1) / 2, cy=(s.height - 1) / 2,
        sigma_q=s.sigma_q, sigma_R_deg=s.sigma_R_deg, sigma_t_m=s.sigma_t_m,
        scene={"n_distractors_range": [0, 3], "occluder_probability": 0.3},
    )  # fmt: skip


# ------------------------------------------------------------------------------------------------- data


def _data_paths(out: Path) -> dict[str, Path]:
    return {sp: out / "work" / f"data_{sp}.npz" for sp in ("train", "val", "test")}


def make_data(out: Path, s: Setup) -> dict[str, Path]:
    """The train/val/test frames, rendered once (cached as npz under out/work) by a child process.

    Rendering runs in its own process because Mesa's llvmpipe and torch's lazily imported triton (torch._dynamo,
    pulled in by the optimizer) load conflicting LLVM builds: importing triton after a GL context exists
    segfaults in this environment.
    """
    import subprocess

    paths = _data_paths(out)
    meta = out / "work" / "data.json"
    if all(p.exists() for p in paths.values()) and meta.exists():
        if json.loads(meta.read_text())["setup"] != asdict(s):
            raise SystemExit(
                f"{out}: its cached data was made with other sizes (--smoke?); use another --out"
            )
        return paths
    cmd = [sys.executable, str(Path(__file__).resolve()), "--only", "data", "--out", str(out)]
    subprocess.run(cmd + (["--smoke"] if s == SMOKE else []), check=True)
    return paths


def render_data(out: Path, s: Setup) -> dict[str, Path]:
    """Render and save the frames (in the process that runs `--only data`)."""
    from keyloc.control.robot_generate import render_robot_frame, sample_robot_frame
    from keyloc.render.renderer import Renderer

    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)
    paths = _data_paths(out)
    robot, kps = _robot()
    cfg = gen_config(s)
    meshes = robot.link_meshes("collision")
    model = cfg.error_model()
    offsets = {"train": 0, "val": 1_000_000, "test": 2_000_000}  # disjoint frame indices of one seed
    t0 = time.time()
    with Renderer(s.width, s.height) as r:
        for sp, n in (("train", s.n_train), ("val", s.n_val), ("test", s.n_test)):
            rec: dict[str, list] = {k: [] for k in ("rgb", "uv", "vis", "z", "prior_uv", "prior_cov",
                                                    "prior_valid", "q", "q_meas", "R", "t", "prior_R", "prior_t")}  # fmt: skip
            for i in range(n):
                p = sample_robot_frame(cfg, robot, kps, s.seed, offsets[sp] + i)
                gt = render_robot_frame(r, p, robot, meshes, kps, model)
                for k, v in (("rgb", gt.rgb), ("uv", gt.uv), ("vis", gt.vis), ("z", gt.z_m),
                             ("prior_uv", gt.prior_uv), ("prior_cov", gt.prior_cov), ("prior_valid", gt.prior_valid),
                             ("q", p.q), ("q_meas", p.q_measured), ("R", p.R), ("t", p.t), ("prior_R", p.prior_R),
                             ("prior_t", p.prior_t)):  # fmt: skip
                    rec[k].append(np.asarray(v))
            np.savez_compressed(paths[sp], K=cfg.K(), **{k: np.stack(v) for k, v in rec.items()})
    (work / "data.json").write_text(json.dumps({"seconds": time.time() - t0, "setup": asdict(s)}, indent=1))
    return paths


def load_split(path: Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


# ------------------------------------------------------------------------------------------------- nets


def _trainer(net: str, s: Setup, k: int):
    from nn_server.trainer import InputConfig, TrainConfig, Trainer

    mc = {**NETS[net], "num_keypoints": k, "output_stride": 4}
    tc = TrainConfig(lr=s.lr, batch_size=s.batch, seed=s.seed, device="cpu")
    return Trainer(mc, InputConfig(height=s.in_h, width=s.in_w), None, tc)


def _samples(d: dict, with_prior: bool):
    from nn_server.trainer import Sample

    out = []
    for i in range(len(d["rgb"])):
        pu = d["prior_uv"][i] if with_prior else None
        pv = d["prior_valid"][i] if with_prior else None
        out.append(Sample(d["rgb"][i], d["uv"][i], d["vis"][i], pu, pv, None, f"f{i}"))
    return out


def predict_split(tr, d: dict, t: int) -> dict:
    """MC-dropout predictions in image px: uv [F,K,2] (mean of t passes), samples [F,t,K,2], moments /
    moments_paper covariances [F,K,2,2], score [F,K]."""
    from nn_server.trainer import Sample, scale_offset
    from nn_server.uncertainty import covariance as C
    from nn_server.uncertainty.predict import raw_covariances, run_passes

    k = d["uv"].shape[1]
    res: dict[str, list] = {"uv": [], "samples": [], "moments": [], "moments_paper": [], "score": []}
    for i in range(len(d["rgb"])):
        pu = d["prior_uv"][i] if tr.model.uses_priors else None
        pv = d["prior_valid"][i] if tr.model.uses_priors else None
        prep = tr.prepare(Sample(d["rgb"][i], np.zeros((k, 2)), np.zeros(k, int), pu, pv), train=False)
        x = tr.input_tensor([prep])
        scale, offset = scale_offset(prep.A)
        with tr.lock:
            arr = run_passes(tr.model, x, tr.heatmap, t=t, seed=i)
        uv, _ = C.to_image_frame(arr.uv, np.zeros((k, 2, 2)), scale, offset)
        smp, _ = C.to_image_frame(arr.samples_uv, np.zeros(arr.samples_uv.shape + (2,)), scale, offset)
        res["uv"].append(uv)
        res["samples"].append(smp)
        res["score"].append(arr.score)
        for m in ("moments", "moments_paper"):
            res[m].append(C.to_image_frame(arr.uv, raw_covariances(arr, m), scale, offset)[1])
    return {key: np.stack(v) for key, v in res.items()}


def run_net(net: str, out: Path, s: Setup, budget_s: float) -> Path:
    """Train `net` for budget_s seconds (or s.max_steps) on the train split, predict val and test."""
    import torch

    paths = make_data(out, s)
    train, val, test = (load_split(paths[sp]) for sp in ("train", "val", "test"))
    k = train["uv"].shape[1]
    tr = _trainer(net, s, k)
    samples = _samples(train, tr.model.uses_priors)
    rng = np.random.default_rng(s.seed)
    losses = []
    t0 = time.time()
    cpu0 = time.process_time()
    while tr.step_count < s.max_steps and (time.time() - t0 < budget_s or tr.step_count == 0):
        batch = [samples[j] for j in rng.choice(len(samples), s.batch, replace=False)]
        losses.append(tr.train_on(batch)["loss"])
    train_s, train_cpu = time.time() - t0, time.process_time() - cpu0
    t1 = time.time()
    pv, pt = predict_split(tr, val, s.mc_t), predict_split(tr, test, s.mc_t)
    work = out / "work"
    np.savez_compressed(work / f"net={net}.npz", **{f"val_{a}": b for a, b in pv.items()},
                        **{f"test_{a}": b for a, b in pt.items()})  # fmt: skip
    info = {
        "net": net, "steps": tr.step_count, "train_s": train_s, "train_cpu_s": train_cpu,
        "predict_s": time.time() - t1, "budget_s": budget_s, "loss_first": losses[0], "loss_last": losses[-1],
        "loss_last10": float(np.mean(losses[-10:])), "losses": losses[:: max(1, len(losses) // 200)],
        "model_config": NETS[net], "bf16": bool(tr.bf16), "torch_threads": torch.get_num_threads(),
    }  # fmt: skip
    p = work / f"net={net}.json"
    p.write_text(json.dumps(info, indent=1))
    return p


# ------------------------------------------------------------------------------------------------- metrics


def _pnp_add(robot, kps, d: dict, uv: np.ndarray, cov: np.ndarray | None, width: int, height: int):
    """Per frame: camera-to-base by PnP from uv [F,K,2] (and cov for a weighted refinement) with the measured
    joints' FK; ADD (m) over the true joint origins; NaN where PnP fails or < 4 predictions are in the image."""
    from keyloc.convert.robot import camera_to_base, keypoints_in_base
    from keyloc.score.keypoint_error import add_keypoints, in_frame_strict

    links, xyz = [k.link for k in kps], np.zeros((len(kps), 3))
    K = d["K"]
    add, n_in = [], []
    for i in range(len(uv)):
        n_in.append(int(in_frame_strict(d["uv"][i], width, height).sum()))
        ok = np.isfinite(uv[i]).all(axis=1) & on_image(uv[i], width, height)
        if ok.sum() < 4:
            add.append(np.nan)
            continue
        idx = np.flatnonzero(ok)
        sub = [links[j] for j in idx]
        try:
            res = camera_to_base(robot, d["q_meas"][i], sub, xyz[idx], uv[i][idx], K,
                                 cov=None if cov is None else cov[i][idx], method="sqpnp",
                                 refine=None if cov is None else "weighted")  # fmt: skip
        except Exception:
            res = None
        if res is None or not res.success:
            add.append(np.nan)
            continue
        pts = keypoints_in_base(robot, d["q"][i], links, xyz)
        add.append(add_keypoints(res.R, res.t, d["R"][i], d["t"][i], pts, np.ones(len(links), bool)))
    return np.asarray(add), np.asarray(n_in)


def _covs(P: dict, split: str, obs_var: float) -> dict:
    """The covariance methods [F,K,2,2] (image px²) of a piece's split; explicit = sample covariance of the t
    passes (1/t) + tau_obs^-1 I (PK-ROKED Eq. 2)."""
    smp = P[f"{split}_samples"]  # [F, t, K, 2]
    d = smp - smp.mean(axis=1, keepdims=True)
    sc = np.einsum("ftki,ftkj->fkij", d, d) / smp.shape[1]
    return {"moments": P[f"{split}_moments"], "moments_paper": P[f"{split}_moments_paper"],
            "explicit": sc + obs_var * np.eye(2)}  # fmt: skip


def _flat(a: np.ndarray, n: int) -> np.ndarray:
    return a.reshape(-1, *a.shape[n:])


def merge(out: Path, s: Setup) -> Path:
    """Score every finished piece and write report.md, report.json and the PNG figures into out."""
    from keyloc.convert.robot import fuse
    from keyloc.score import keypoint_error as KE
    from nn_server.uncertainty.calibration import fit_from_errors, observation_variance

    work = out / "work"
    paths = make_data(out, s)
    val, test = load_split(paths["val"]), load_split(paths["test"])
    robot, kps = _robot()
    W, H = s.width, s.height
    gt_val, gt_test = _flat(val["uv"], 2), _flat(test["uv"], 2)
    methods: dict[str, dict] = {}
    curves: dict[str, dict] = {}

    def score(name: str, uv_t: np.ndarray, extra: dict) -> None:
        flat = _flat(uv_t, 2)
        err = np.linalg.norm(flat - gt_test, axis=1)[KE.in_frame(gt_test, W, H)]
        auc = KE.dream_pck_auc(flat, gt_test, W, H)
        pck = KE.pck_at_thresholds(flat, gt_test, W, H)
        methods[name] = {"pck_auc_20px": auc["l2_error_auc"], "median_px": float(np.median(err)),
                         "mean_px": float(np.mean(err)), "pck@2.5px": float(np.mean(err <= 2.5)),
                         "pck@5px": float(np.mean(err <= 5)), "pck@10px": float(np.mean(err <= 10)), **extra}  # fmt: skip
        curves.setdefault("pck", {})[name] = pck.tolist()

    def add_auc(name: str, uv_t: np.ndarray, cov_t: np.ndarray | None) -> None:
        add, n_in = _pnp_add(robot, kps, test, uv_t, cov_t, W, H)
        a = KE.dream_add_auc(add, n_in)
        methods[name].update(add_auc=a["add_auc"], add_median_mm=None if a["add_median"] is None
                             else MM_PER_M * a["add_median"], pnp_found=a["num_pnp_found"],
                             pnp_possible=a["num_pnp_possible"])  # fmt: skip
        finite = np.sort(add[np.isfinite(add)])
        xs = np.linspace(0, 0.1, 101)
        denom = max(1, int((n_in >= 4).sum()))
        curves.setdefault("add", {})[name] = (np.searchsorted(finite, xs, side="right") / denom).tolist()

    def precision(name: str, uv_t: np.ndarray, cov_t: np.ndarray) -> list:
        return KE.precision_at_s(_flat(uv_t, 2), _flat(cov_t, 2), gt_test, W, H, S_CURVE).tolist()

    # the FK prior alone
    score("prior", test["prior_uv"], {})
    add_auc("prior", test["prior_uv"], None)
    curves.setdefault("precision", {})["prior (first order)"] = precision(
        "prior", test["prior_uv"], test["prior_cov"]
    )
    methods["prior"]["precision@1,2,3"] = [curves["precision"]["prior (first order)"][i] for i in (4, 8, 12)]

    infos = {}
    for net in NETS:
        jp, zp = work / f"net={net}.json", work / f"net={net}.npz"
        if not (jp.exists() and zp.exists()):
            continue
        infos[net] = json.loads(jp.read_text())
        with np.load(zp) as z:
            P = {k: z[k] for k in z.files}
        # calibration on val: tau_obs^-1 for explicit, then one scale per method
        ev = _flat(P["val_uv"], 2) - gt_val
        inf = KE.in_frame(gt_val, W, H)
        obs = observation_variance(ev[inf])

        cv, ct = _covs(P, "val", obs), _covs(P, "test", obs)
        cal = fit_from_errors(ev[inf], {m: _flat(cv[m], 2)[inf] for m in COV_METHODS}, obs, s.mc_t)
        label = LABELS[net]
        score(net, P["test_uv"], {"steps": infos[net]["steps"], "train_s": infos[net]["train_s"]})
        add_auc(net, P["test_uv"], None)
        prec = {}
        for m in COV_METHODS:
            curves["precision"][f"{label} {m}"] = precision(net, P["test_uv"], ct[m])
            curves["precision"][f"{label} {m} (cal)"] = precision(net, P["test_uv"], ct[m] * cal.scales[m])
            prec[m] = [curves["precision"][f"{label} {m} (cal)"][i] for i in (4, 8, 12)]
        methods[net]["precision@1,2,3 (cal)"] = prec
        methods[net]["calibration_scales"] = dict(cal.scales)
        # fusion with the FK prior (detection: calibrated moments)
        cd = ct["moments"] * cal.scales["moments"]
        fu, fc = fuse(
            _flat(test["prior_uv"], 2), _flat(test["prior_cov"], 2), _flat(P["test_uv"], 2), _flat(cd, 2)
        )
        fu, fc = fu.reshape(P["test_uv"].shape), fc.reshape(cd.shape)
        fname = f"{net}+FK"
        score(fname, fu, {})
        add_auc(fname, fu, None)
        curves["precision"][f"{label} x FK prior (fused)"] = precision(fname, fu, fc)
        methods[fname]["precision@1,2,3"] = [
            curves["precision"][f"{label} x FK prior (fused)"][i] for i in (4, 8, 12)
        ]

    report = {
        "experiment": "panda", "synthetic_only": True,
        "note": "no real Panda photos are available here; all numbers are on held-out renders",
        "setup": asdict(s), "machine": machine(), "pieces": infos, "methods": methods, "curves": curves,
        "precision_s": S_CURVE.tolist(), "pck_c_px": KE.PCK_AT_PX.tolist(), "add_x_m": np.linspace(0, 0.1, 101).tolist(),
    }  # fmt: skip
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    plots(out, report)
    (out / "report.md").write_text(markdown(report))
    return out / "report.md"


def machine() -> dict:
    import torch

    load = [round(x, 1) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "loadavg": load, "torch": torch.__version__,
            "cuda": torch.cuda.is_available(), "python": platform.python_version(),
            "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}  # fmt: skip


def plots(out: Path, rep: dict) -> None:
    import matplotlib.pyplot as plt

    from keyloc.score.keypoint_error import ideal_precision_chi2

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, ys in rep["curves"]["pck"].items():
        ax.plot(rep["pck_c_px"], ys, label=_label(name), ls="--" if "+FK" in name else "-")
    ax.set(
        xlabel="c [px] (320x240 image)",
        ylabel="PCK@c",
        title="Panda, synthetic test: PCK@c (PK-ROKED Fig. 3)",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "pck_curves.png", dpi=120)
    plt.close(fig)

    prec = rep["curves"]["precision"]
    s = np.asarray(rep["precision_s"])
    groups = [("FK prior / fusion", [k for k in prec if "prior" in k])]
    for net in NETS:
        ks = [k for k in prec if k.startswith(LABELS[net] + " ") and "prior" not in k]
        if ks:
            groups.append((LABELS[net], ks))
    fig, axes = plt.subplots(1, len(groups), figsize=(4 * len(groups), 3.6), squeeze=False)
    for ax, (title, ks) in zip(axes[0], groups):
        ax.plot(s, ideal_precision_chi2(s), "k:", label="ideal 1-exp(-s²/2)")
        for k in ks:
            ax.plot(
                s, prec[k], ls="-" if "(cal)" in k or "prior" in k else "--", label=k.replace(title + " ", "")
            )
        ax.set(xlabel="s", ylabel="precision@s", title=title, ylim=(0, 1.02))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.suptitle("precision@s (PK-ROKED Fig. 4), synthetic test")
    fig.tight_layout()
    fig.savefig(out / "precision_at_s.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    x = 100 * np.asarray(rep["add_x_m"])
    for name, ys in rep["curves"]["add"].items():
        auc = rep["methods"][name].get("add_auc")
        lab = f"{_label(name)} (AUC {auc:.3f})" if auc is not None else _label(name)
        ax.plot(x, ys, label=lab, ls="--" if "+FK" in name else "-")
    ax.set(
        xlabel="ADD threshold [cm]", ylabel="fraction of frames", title="camera-to-robot pose: ADD (DREAM)"
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "add_auc.png", dpi=120)
    plt.close(fig)


def _budgets(rep: dict) -> str:
    b = sorted({p["budget_s"] for p in rep["pieces"].values()})
    return ", ".join(f"{x:.0f} s" for x in b) or "–"


def _label(name: str) -> str:
    if name.endswith("+FK"):
        return LABELS[name[:-3]] + " x FK prior (fused)"
    return LABELS.get(name, "FK prior alone" if name == "prior" else name)


def _f(v, nd=3) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def markdown(rep: dict) -> str:
    s, m = rep["setup"], rep["machine"]
    lines = [
        "# Panda: ROKED vs PK-ROKED vs DREAM-style vs DREAM w/ PK (synthetic only)",
        "",
        "**No real Panda photos are available here**: every number below is on held-out renders of the URDF's",
        "collision meshes with randomized backgrounds, lights and distractors. Do not read them as real-photo results.",
        "",
        f"- Machine: {m['platform']}, {m['cpu_count']} CPUs (shared; load average at merge {m['loadavg']}), "
        f"torch {m['torch']}, CUDA {m['cuda']}; {m['date_utc']} UTC.",
        f"- Data: {s['n_train']} train / {s['n_val']} val (calibration) / {s['n_test']} test frames at "
        f"{s['width']}x{s['height']} (f = {s['focal']} px), network input {s['in_w']}x{s['in_h']}, 7 DREAM keypoints.",
        f"- FK prior error model: sigma_q = {s['sigma_q']} rad per joint, sigma_R = {s['sigma_R_deg']} deg, "
        f"sigma_t = {s['sigma_t_m'] * MM_PER_M:.0f} mm (base-to-camera).",
        f"- Training: batch {s['batch']}, Adam lr {s['lr']}, from random initialisation (no ImageNet weights offline); "
        f"MC dropout t = {s['mc_t']} at test time.",
        f"- Budget: {_budgets(rep)} of training per net (wall clock); CPU time per piece in the notes below. "
        "Command: `python experiments/panda.py --budget B --out DIR` (or pieces with `--only`, then `--merge`).",
        "",
        "| method | train steps (s) | PCK AUC@20px | median px | PCK@5px | PCK@10px | ADD AUC | ADD median mm | PnP ok |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rep["methods"].items():
        steps = f"{r['steps']} ({r['train_s']:.0f})" if "steps" in r else "–"
        ok = f"{r.get('pnp_found', '–')}/{r.get('pnp_possible', '–')}"
        lines.append(
            f"| {_label(name)} | {steps} | {_f(r['pck_auc_20px'])} | "
            f"{_f(r['median_px'], 2)} | {_f(r['pck@5px'])} | {_f(r['pck@10px'])} | {_f(r.get('add_auc'))} | "
            f"{_f(r.get('add_median_mm'), 1)} | {ok} |"
        )
    lines += ["", "precision@s at s = 1, 2, 3 (ideal 0.393, 0.865, 0.989):", "",
              "| method | s=1 | s=2 | s=3 |", "|---|---|---|---|"]  # fmt: skip
    for name, r in rep["methods"].items():
        if "precision@1,2,3" in r:
            p = r["precision@1,2,3"]
            lines.append(f"| {_label(name)} (uncalibrated) | " + " | ".join(_f(v) for v in p) + " |")
        for meth, p in (r.get("precision@1,2,3 (cal)") or {}).items():
            lines.append(
                f"| {LABELS[name]} {meth} (calibrated on val) | " + " | ".join(_f(v) for v in p) + " |"
            )
    lines += [
        "",
        "Figures: `pck_curves.png` (PCK@c, PK-ROKED Fig. 3), `precision_at_s.png` (Fig. 4), `add_auc.png` (DREAM's",
        "ADD curve and AUC). Raw numbers: `report.json`.",
        "",
        "Notes:",
        "- 'prior' is the FK prior alone (measured joints through the perturbed calibration); a PK network is",
        "  useful only where it beats it. 'x FK prior (fused)' is the per-keypoint Gaussian product of the detection",
        "  (calibrated moments covariance) and the prior; it ignores the correlation between keypoints (the joint",
        "  and calibration errors move all prior keypoints together), so its covariances are optimistic.",
        "- PnP (sqpnp) uses the FK of the measured joints as 3-D points; ADD is over the true joint origins.",
        f"- Pixel thresholds are in the {s['width']}x{s['height']} frame (DREAM's 20 px AUC threshold is for 640x480).",
        "- heteroscedastic covariances need a log-variance head and are not part of this comparison.",
    ]
    for net, info in rep["pieces"].items():
        lines.append(f"- {LABELS[net]}: {info['steps']} steps in {info['train_s']:.0f} s wall "
                     f"({info['train_cpu_s']:.0f} s CPU, {info['torch_threads']} thread(s), bf16 {info['bf16']}), "
                     f"loss {info['loss_first']:.4g} -> {info['loss_last10']:.4g} (mean of the last 10).")  # fmt: skip
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------- CLI


def _nets(only: str | None) -> list[str] | None:
    """'net=pk,roked' -> ['pk_roked', 'roked']; 'data' -> []; None -> all."""
    if only is None:
        return None
    if only == "data":
        return []
    key, _, val = only.partition("=")
    if key != "net" or not val:
        raise SystemExit(f"--only: expected 'data' or 'net=NAME[,NAME]', got {only!r}")
    out = []
    for v in val.split(","):
        v = ALIASES.get(v.strip().lower(), v.strip().lower())
        if v not in NETS:
            raise SystemExit(f"--only: unknown net {v!r}; one of {list(NETS)} (or pk)")
        out.append(v)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(REPO / "experiments" / "reports" / "panda"))
    ap.add_argument("--budget", default="10m", help="training time per net (e.g. 10m, 90s)")
    ap.add_argument("--only", default=None, help="'data' or 'net=roked,pk,dream,dream_pk'")
    ap.add_argument("--merge", action="store_true", help="only build the report from the finished pieces")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, 2 steps per net (~30 s)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the machine is shared)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    s = SMOKE if args.smoke else Setup()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    budget = parse_budget(args.budget)
    if not args.merge:
        nets = _nets(args.only)
        t0 = time.time()
        if nets == []:
            render_data(out, s)
            print(f"panda: data rendered in {out / 'work'} ({time.time() - t0:.0f} s)", flush=True)
            return 0
        make_data(out, s)
        print(f"panda: data ready in {out / 'work'} ({time.time() - t0:.0f} s)", flush=True)
        for net in list(NETS) if nets is None else nets:
            p = run_net(net, out, s, budget)
            print(f"panda: {net} done: {p}", flush=True)
        if args.only is not None:
            return 0
    rep = merge(out, s)
    for name in ("report.md", "report.json", "pck_curves.png", "precision_at_s.png", "add_auc.png"):
        print(f"panda: wrote {out / name}")
    del rep
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
