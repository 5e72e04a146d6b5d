"""keyloc evaluate --model m.pt --dataset DIR --keypoints kp.json --out REPORT [--split test] [--obj-id N]
                [--models DIR] [--targets FILE] [--pnp SPEC ...] [--mc T] [--cov-method M ...]
                [--fit-confidence [--false-alarm A] [--confidence-out M2.pt]] [--absent DIR]

Runs Convert (NN predict -> PnP) over every target of a BOP dataset, synthetic or real, and writes to REPORT/:
metrics.json (every metric of the scoring library, per target and aggregated), estimates.csv (BOP results
format, t in mm), report.md (tables laid out like the thesis's Tables 5.9 and 5.10, BOP AR, DREAM AUCs, the
numbers behind PK-ROKED's Figs. 3 and 4), pck_at_c.png, precision_at_s.png, add_accuracy.png and
contact_sheet.png.

Comparisons take one flag: several --model files, several --pnp specs ("[ransac+]METHOD[+lm|+weighted]") or
several --cov-method names each add runs (the cross product) to the same report. The network runs once per
image for each (model, covariance method); the PnP variants reuse its keypoints.

Pose confidence (docs/guide/convert.md, "Pose confidence"): every run reports how many wrong poses (ADD(-S) ≥
0.1 d) its `valid` flag refuses and how many correct ones it keeps, and the ROC curve (confidence_roc.png).
--fit-confidence fits the confidence's parameters on this dataset (use a VALIDATION set, never the held-out
one) at --false-alarm (default 0.05) and stores them in the checkpoint's calibration["pose_confidence"]
(atomically, in place or in --confidence-out); the report's confidence figures are then in-sample. --absent DIR
predicts every image in DIR (PNG or JPEG, the dataset's camera; images without the object) and reports the
fraction flagged.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from clients import args as cli


def add_parser(subparsers) -> None:
    summary = "run predict over a BOP dataset and write metrics.json, estimates.csv, report.md and plots"
    p = cli.add_command(subparsers, "evaluate", summary, __doc__)
    p.add_argument("--model", required=True, nargs="+", help="checkpoint(s); several = one run each")
    p.add_argument("--dataset", required=True, help="BOP / keyloc dataset folder")
    p.add_argument("--keypoints", required=True, help="keypoint-set file the model(s) were trained on")
    p.add_argument("--out", required=True, help="report folder (created)")
    p.add_argument(
        "--split", default=None, help="split folder (default: the dataset's only split, or 'test')"
    )
    p.add_argument(
        "--obj-id", type=int, default=None, help="object to evaluate (default: the dataset's only one)"
    )
    p.add_argument(
        "--models", default=None, help="models folder for scoring (default DIR/models_eval, else DIR/models)"
    )
    p.add_argument(
        "--targets", default=None, help="BOP targets file (default: every GT instance of the object)"
    )
    p.add_argument(
        "--pnp",
        nargs="+",
        default=None,
        help="PnP spec(s); several = one run each (default: the model's: ransac+epnp_iterative+lm at 5 px for "
        "two-stage models, epnp_iterative otherwise)",
    )
    p.add_argument(
        "--ransac-px", type=float, default=None, help="RANSAC threshold (default 5 two-stage, else 8)"
    )
    p.add_argument(
        "--refine",
        action="store_true",
        default=None,
        help="two-stage models: crop again at the box of the first pose and solve again (default: the model's)",
    )
    p.add_argument(
        "--mc",
        type=int,
        default=None,
        help="MC-dropout passes t (1 = deterministic; default 20, 1 for resnet_reg)",
    )
    p.add_argument(
        "--cov-method", nargs="+", default=[None], help="NN covariance method(s); several = one run each"
    )
    p.add_argument("--min-score", type=float, default=None, help="default 0 two-stage, else 0.1")
    p.add_argument("--max-targets", type=int, default=None, help="evaluate only the first N targets")
    p.add_argument("--no-vsd", action="store_true", help="skip AR_VSD even where the dataset has depth")
    p.add_argument("--contact", type=int, default=12, help="overlays in the contact sheet (default 12)")
    p.add_argument(
        "--fit-confidence",
        action="store_true",
        help="fit the pose confidence on this (validation) dataset and store it in the checkpoint",
    )
    p.add_argument(
        "--false-alarm",
        type=float,
        default=0.05,
        help="--fit-confidence: fraction of correct poses flagged at the threshold (default 0.05)",
    )
    p.add_argument(
        "--confidence-out",
        default=None,
        help="--fit-confidence: write the checkpoint with the fitted confidence here (default: in place)",
    )
    p.add_argument(
        "--absent", default=None, help="folder of images without the object: report how many are flagged"
    )
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--scene", default=None, help="scene_server endpoint (default: start one on loopback)")
    p.add_argument("--nn", default=None, help="nn_server endpoint (default: start one on loopback)")
    p.set_defaults(func=run)


def refuse_pool(root: Path) -> None:
    """ValueError when --dataset is a view pool (keyloc/formats/pool.py): training input, not a dataset."""
    from keyloc.formats.pool import POOL_FORMAT

    try:
        fmt = json.loads((root / "manifest.json").read_text()).get("format")
    except (OSError, ValueError, AttributeError):
        return  # no manifest, or one the dataset reader reports on
    if fmt == POOL_FORMAT:
        raise ValueError(
            f"--dataset {root} is a view pool (keyloc pool), not a dataset: make one with keyloc generate"
        )


def _split(root: Path, split: str | None) -> str | None:
    if split is not None:
        return split
    if (root / "test").is_dir() and not (root / "manifest.json").exists():
        return "test"
    return None


def load_object(dataset, obj_id: int, models_dir: Path | None, kp3d):
    """ObjectModel for scoring: models_eval (or models) vertices in metres, diameter, symmetries, faces."""
    import numpy as np
    import trimesh

    from keyloc.convert.symmetry import has_symmetries, identity_only, symmetry_transformations
    from keyloc.pixels import MM_PER_M
    from keyloc.score.evaluate import ObjectModel
    from keyloc.score.pose_error import model_diameter
    from keyloc.score.recall import Model

    root = dataset.root
    if models_dir is None:
        models_dir = root / "models_eval" if (root / "models_eval").is_dir() else root / "models"
    path = models_dir / f"obj_{obj_id:06d}.ply"
    if not path.exists():
        raise ValueError(f"{path}: no model to score with (pass --models DIR)")
    mesh = trimesh.load(str(path), process=False)
    pts = np.asarray(mesh.vertices, np.float64) / MM_PER_M  # BOP models are in mm
    faces = np.asarray(mesh.faces, np.int64) if hasattr(mesh, "faces") and len(mesh.faces) else None
    info = dataset.models_info.get(str(obj_id)) or dataset.models_info.get(obj_id) or {}
    diameter = float(info["diameter"]) / MM_PER_M if "diameter" in info else model_diameter(pts)
    syms = symmetry_transformations(info) if has_symmetries(info) else identity_only()
    model = Model(pts=pts, diameter=diameter, syms=syms, faces=faces)
    return ObjectModel(model, has_symmetries(info), kp3d, faces, pts if faces is not None else None)


def build_targets(dataset, obj_id: int) -> list[dict]:
    targets = []
    for scene_id, im_id in dataset.frames():
        fr = dataset.frame(scene_id, im_id)
        n = sum(1 for inst in fr.instances if inst.obj_id == obj_id)
        if n:
            targets.append({"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id, "inst_count": n})
    return targets


def gt_record_fields(frame, inst, kp3d, obj, width: int, height: int, dataset_kp_matches: bool) -> dict:
    """GT inputs of a TargetRecord: projected keypoints, vis, bbox_obj and object area."""
    import numpy as np

    from keyloc.camera import project
    from keyloc.formats.bop_reader import bbox_of_points
    from keyloc.score.pose_error import silhouette_polygon

    uv_gt, _ = project(kp3d, frame.K, inst.R, inst.t)
    vis = inst.vis if (dataset_kp_matches and inst.vis is not None and len(inst.vis) == len(kp3d)) else None
    if inst.bbox_obj is not None and inst.bbox_obj[2] > 0:
        bbox = np.asarray(inst.bbox_obj, np.float64)
    else:
        uv_m, _ = project(obj.model.pts, frame.K, inst.R, inst.t)
        bbox = np.asarray(bbox_of_points(uv_m[np.isfinite(uv_m).all(axis=1)]), np.float64)
    if inst.px_count_all is not None and inst.px_count_all > 0:
        area = float(inst.px_count_all)
    elif obj.faces_for_iou is not None:
        area = float(
            silhouette_polygon(obj.vertices_for_iou, obj.faces_for_iou, frame.K, inst.R, inst.t).area
        )
    else:
        area = float(bbox[2] * bbox[3])
    return {"uv_gt": uv_gt, "vis": vis, "bbox_obj": bbox, "px_count_all": area}


def check_confidence_target(model_path: str) -> None:
    """--fit-confidence writes into a two-stage checkpoint only: the NN service reports its calibration (where
    the Predictor reads calibration["pose_confidence"]) for two-stage models. Raises ValueError otherwise."""
    import torch

    torch.set_num_threads(1)
    from nn_server import checkpoint as C
    from nn_server.two_stage.model import is_two_stage

    try:
        ck = C.load_checkpoint(model_path)
    except C.CheckpointError as e:
        raise ValueError(str(e)) from None
    if not is_two_stage(ck):
        raise ValueError(
            f"--fit-confidence: {model_path} is not a two-stage checkpoint (only those carry it)"
        )


def store_pose_confidence(model_path: str | Path, params: dict, out_path: str | Path | None = None) -> Path:
    """Write the checkpoint with calibration["pose_confidence"] = params to out_path (default: model_path),
    atomically (nn_server.checkpoint.save_checkpoint: *.tmp, fsync, os.replace)."""
    import torch

    torch.set_num_threads(1)
    from keyloc.convert.confidence import check_params
    from nn_server import checkpoint as C

    ck = C.load_checkpoint(model_path)
    ck["calibration"] = {**(ck.get("calibration") or {}), "pose_confidence": check_params(params)}
    return C.save_checkpoint(out_path or model_path, ck)


def absent_images(folder: Path) -> list[Path]:
    """The PNG and JPEG files of a folder, sorted; ValueError when there are none."""
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not files:
        raise ValueError(f"--absent {folder}: no PNG or JPEG images")
    return files


def fit_confidence(run_, obj, false_alarm: float, dataset: str) -> dict:
    """Fit the pose confidence on a run's records (keyloc/convert/confidence.py)."""
    from keyloc.convert import confidence as conf
    from keyloc.score.evaluate import pose_correct

    recs = [
        r
        for r in run_.records
        if r.success and r.confidence is not None and r.confidence["n_inliers"] is not None
    ]
    return conf.fit_pose_confidence(
        [conf.stats_of(r.confidence) for r in recs],
        [pose_correct(r, obj) for r in recs],
        false_alarm,
        fitted_on=f"{dataset}: {len(run_.records)} targets, {len(recs)} poses, ADD(-S) < 0.1 d as correct",
    )


@dataclass
class EvalInputs:
    """What `keyloc evaluate` checked before any service starts: the dataset, object, targets and images."""

    specs: list | None  # PnPSpec per --pnp; None = the model's
    keypoints: object  # KeypointSet
    root: Path
    dataset: object  # bop_reader.Dataset
    obj_id: int
    targets: list[dict]
    absent: list[Path]
    obj: object  # ObjectModel
    ds_kp_matches: bool  # the dataset's keypoint set is the evaluated one (its vis codes apply)


def run(args) -> int:
    from tqdm import tqdm

    from keyloc.formats.bop_reader import DatasetError
    from protocol.client import RemoteError, ServiceTimeout

    from .evaluate_report import write_outputs

    out = Path(args.out)
    try:
        inp = prepare_inputs(args)
    except (ValueError, DatasetError, OSError) as e:
        print(f"keyloc evaluate: {e}", file=sys.stderr)
        return 1

    # the --absent images are predicted with the first target's camera
    first_frame = inp.dataset.frame(int(inp.targets[0]["scene_id"]), int(inp.targets[0]["im_id"]))
    n_jobs = len(args.model) * len(args.cov_method) * len(inp.targets)
    bar = tqdm(total=n_jobs, desc="evaluate", unit="target", disable=args.no_progress, file=sys.stderr)
    try:
        runs, gt_lists, frames = predict_runs(args, inp, first_frame.K, bar)
    except (RemoteError, ServiceTimeout, ValueError, RuntimeError) as e:
        bar.close()
        print(f"keyloc evaluate: {e}", file=sys.stderr)
        return 1
    bar.close()

    fitted = None
    if args.fit_confidence:
        try:
            fitted = fit_confidence(runs[0], inp.obj, args.false_alarm, str(inp.root))
            dest = store_pose_confidence(args.model[0], fitted, args.confidence_out)
        except (ValueError, OSError) as e:
            print(f"keyloc evaluate: --fit-confidence: {e}", file=sys.stderr)
            return 1
        _apply_fitted_confidence(runs, fitted, dest)

    metrics = score_runs(args, inp, runs, gt_lists, frames, fitted)
    written = write_outputs(out, metrics, runs)
    written.append(write_contact_sheet(out / "contact_sheet.png", inp, runs[0].records, frames, args.contact))
    for w_ in written:
        print(f"wrote {w_}")
    _print_summary(metrics["runs"][runs[0].label]["aggregate"], runs[0].label)
    return 0


def prepare_inputs(args: argparse.Namespace) -> EvalInputs:
    """Read and check everything the run needs before a service starts, so that a bad argument costs no
    model load. Raises ValueError, DatasetError or OSError with the message to print."""
    import numpy as np

    from clients.predictor import PnPSpec, load_keypoint_set
    from keyloc.formats.bop_reader import Dataset
    from keyloc.score.recall import load_targets

    px = args.ransac_px if args.ransac_px is not None else 8.0
    specs = [PnPSpec.parse(s, px) for s in args.pnp] if args.pnp else None
    keypoints = load_keypoint_set(args.keypoints)
    root = Path(args.dataset)
    refuse_pool(root)
    dataset = Dataset(root, _split(root, args.split))
    targets = load_targets(args.targets) if args.targets else None
    obj_id, targets = _select_targets(args, dataset, targets)
    if args.fit_confidence:
        if len(args.model) != 1:
            raise ValueError("--fit-confidence takes one --model")
        if not 0.0 < args.false_alarm < 1.0:
            raise ValueError(f"--false-alarm must be in (0, 1), got {args.false_alarm}")
        check_confidence_target(args.model[0])
    absent = absent_images(Path(args.absent)) if args.absent else []
    kp3d = keypoints.xyz
    obj = load_object(dataset, obj_id, Path(args.models) if args.models else None, kp3d)
    ds_kp = dataset.keypoints_xyz(obj_id)
    ds_kp_matches = ds_kp is not None and ds_kp.shape == kp3d.shape and np.allclose(ds_kp, kp3d, atol=1e-9)
    return EvalInputs(specs, keypoints, root, dataset, obj_id, targets, absent, obj, ds_kp_matches)


def _select_targets(args, dataset, targets: list[dict] | None) -> tuple[int, list[dict]]:
    """The object to evaluate (--obj-id, else the only one) and its targets (--targets, else every GT
    instance), cut to --max-targets. Raises ValueError when the object is ambiguous or has no target."""
    obj_ids = sorted({int(t["obj_id"]) for t in targets}) if targets else dataset.obj_ids()
    obj_id = args.obj_id
    if obj_id is None:
        if len(obj_ids) != 1:
            raise ValueError(f"the dataset has objects {obj_ids}: pass --obj-id")
        obj_id = obj_ids[0]
    if targets is None:
        targets = build_targets(dataset, obj_id)
    targets = [t for t in targets if int(t["obj_id"]) == obj_id]
    if args.max_targets:
        targets = targets[: args.max_targets]
    if not targets:
        raise ValueError(f"no targets for object {obj_id}")
    return obj_id, targets


def predict_runs(args: argparse.Namespace, inp: EvalInputs, absent_K, bar) -> tuple[list, dict, dict]:
    """Predict every target (and --absent image) with each (model, covariance method); the PnP specs of one
    predictor share its network output. Returns the runs, the GT lists by frame key and the frames by key.
    absent_K: the camera of the --absent images; bar: the progress bar, one step per target and predictor."""
    from clients.predictor import PredictConfig, Predictor

    from .services import services

    runs: list = []
    gt_lists: dict = {}
    frames: dict = {}
    with services(args.scene, args.nn) as (scene_ep, nn_ep):
        for model_path in args.model:
            for cov_method in args.cov_method:
                config = PredictConfig(
                    pnp=inp.specs[0] if inp.specs else None,
                    mc=args.mc,
                    min_score=args.min_score,
                    cov_method=cov_method,
                    refine=args.refine,
                    confidence=False if args.fit_confidence else None,  # refitted: stored ones ignored
                )
                with Predictor(scene_ep, nn_ep, model_path, inp.keypoints, config) as predictor:
                    run_specs = inp.specs or [predictor.config.pnp]
                    group = _runs_of_predictor(args, predictor, model_path, cov_method, run_specs)
                    runs += group
                    size = _predict_targets(predictor, inp, group, run_specs, gt_lists, frames, bar)
                    _predict_absent(predictor, inp, group, run_specs, size, absent_K)
    return runs, gt_lists, frames


def _runs_of_predictor(args, predictor, model_path: str, cov_method: str | None, run_specs: list) -> list:
    """One empty Run per PnP spec of a predictor, labelled model[/cov method]/spec[+refine]."""
    from keyloc.score.evaluate import Run

    min_score = predictor.config.min_score
    group = []
    for spec in run_specs:
        label = Path(model_path).stem
        if len(args.cov_method) > 1 or cov_method:
            label += f"/{cov_method or 'default'}"
        refine = bool(predictor.config.refine and predictor.two_stage)
        label += f"/{spec}" + ("+refine" if refine else "")
        run_cfg = {
            "model": str(model_path),
            "cov_method": cov_method,
            "pnp": str(spec),
            "mc": args.mc,
            "min_score": min_score,
            "refine": refine,
        }
        group.append(Run(label, run_cfg))
    return group


def _predict_targets(
    predictor, inp: EvalInputs, group: list, run_specs: list, gt_lists: dict, frames: dict, bar
) -> tuple[int, int]:
    """Predict every target once per PnP spec into the group's runs; fills gt_lists and frames (by frame key).
    Returns the last target's image size (w, h), the dataset's camera."""
    from keyloc.score.recall import GtInstance

    for tg in inp.targets:
        frame = inp.dataset.frame(int(tg["scene_id"]), int(tg["im_id"]))
        image = inp.dataset.load_rgb(frame)
        h, w = image.shape[:2]
        insts = [i for i in frame.instances if i.obj_id == inp.obj_id]
        # the target instance: the most visible one of the object
        inst = max(insts, key=lambda i: i.visib_fract if i.visib_fract is not None else 1.0)
        gt_lists[frame.key] = [
            GtInstance(i.obj_id, i.R, i.t, i.visib_fract if i.visib_fract is not None else 1.0)
            for i in frame.instances
        ]
        gtf = gt_record_fields(frame, inst, inp.keypoints.xyz, inp.obj, w, h, inp.ds_kp_matches)
        for run_, spec in zip(group, run_specs):
            t0 = time.perf_counter()
            est = predictor.estimate(image, frame.K, (w, h), spec)
            run_.records.append(
                _target_record(est, frame, inst, inp.obj_id, w, h, gtf, time.perf_counter() - t0)
            )
        if len(frames) < 10_000:
            frames.setdefault(frame.key, frame)
        bar.update(1)
    return (w, h)


def _target_record(est: dict, frame, inst, obj_id: int, w: int, h: int, gtf: dict, time_s: float):
    """The TargetRecord of one estimate of one target, with its GT fields (gt_record_fields)."""
    from keyloc.score.evaluate import TargetRecord

    return TargetRecord(
        scene_id=frame.scene_id,
        im_id=frame.im_id,
        obj_id=obj_id,
        gt_id=inst.gt_id,
        K=frame.K,
        width=w,
        height=h,
        R_gt=inst.R,
        t_gt=inst.t,
        uv_pred=est["uv"],
        cov_pred=est["cov"],
        score=est["score"],
        used=est["used"],
        pose=est["pose"],
        time_s=time_s,
        box_pred=est["box"],
        found=est["found"],
        localizer_score=est["localizer_score"],
        confidence=est["confidence"],
        **gtf,
    )


def _predict_absent(predictor, inp: EvalInputs, group: list, run_specs: list, size: tuple, K) -> None:
    """Predict every --absent image (camera K) into the runs' `absent` lists.
    Raises ValueError for an image whose size is not the dataset's."""
    for path in inp.absent:
        image = _read_rgb(path)
        h, w = image.shape[:2]
        if (w, h) != size:
            raise ValueError(f"--absent {path}: {w}x{h}, the dataset's images are {size[0]}x{size[1]}")
        for run_, spec in zip(group, run_specs):
            est = predictor.estimate(image, K, (w, h), spec)
            run_.absent.append({**est["confidence"], "found": bool(est["found"])})


def _apply_fitted_confidence(runs: list, fitted: dict, dest: Path) -> None:
    """Decide every run's confidence again with the fitted parameters and say what was fitted and written."""
    from keyloc.score.evaluate import redecide

    for run_ in runs:
        redecide(run_, fitted)
    det = fitted["validation_detection"]
    print(
        f"pose confidence: {fitted['score']} score, threshold {fitted['threshold']:.4g} on {fitted['n_correct']} "
        f"correct and {fitted['n_wrong']} wrong poses: {fitted['validation_false_alarm']:.1%} of the correct "
        f"flagged, {'-' if det is None else f'{det:.1%}'} of the wrong; wrote {dest}"
    )


def score_runs(
    args: argparse.Namespace, inp: EvalInputs, runs: list, gt_lists: dict, frames: dict, fitted: dict | None
) -> dict:
    """metrics.json's content: the dataset, object and keypoint set, and every run's aggregate (with AR_VSD
    where every frame has depth, unless --no-vsd)."""
    from tqdm import tqdm

    from keyloc.score.evaluate import aggregate, scenes_from_records

    scenes = scenes_from_records(runs[0].records, gt_lists)
    depth_loader = None
    if not args.no_vsd and all(f.depth_path is not None for f in frames.values()):

        def depth_loader(scene_id: int, im_id: int):
            return inp.dataset.load_depth(inp.dataset.frame(scene_id, im_id))

    metrics = _metrics_header(args, inp)
    if fitted is not None:
        metrics["confidence_fit"] = {**fitted, "written_to": str(args.confidence_out or args.model[0])}
    objects = {inp.obj_id: inp.obj}
    for run_ in tqdm(runs, desc="score", unit="run", disable=args.no_progress, file=sys.stderr):
        metrics["runs"][run_.label] = aggregate(run_, objects, inp.targets, scenes, depth_loader)
    return metrics


def _metrics_header(args, inp: EvalInputs) -> dict:
    from protocol import keyloc_version

    return {
        "format": "keyloc.evaluation",
        "version": 1,
        "keyloc_version": keyloc_version(),
        "dataset": str(inp.root),
        "split": inp.dataset.split,
        "obj_ids": [inp.obj_id],
        "diameters_m": [inp.obj.model.diameter],
        "symmetric": inp.obj.symmetric,
        "keypoints": str(args.keypoints),
        "keypoints_sha256": inp.keypoints.sha256,
        "n_targets": len(inp.targets),
        "targets": inp.targets,
        "units": {"length": "m", "angle": "deg", "pixel": "px"},
        "runs": {},
    }


def write_contact_sheet(path: Path, inp: EvalInputs, recs: list, frames: dict, n: int) -> Path:
    """Overlays of n evenly spaced targets of a run (GT outline cyan, estimate green), 4 to a row."""
    import cv2
    import numpy as np

    from clients.overlay import contact_sheet, draw_pose_overlay

    pick = np.unique(np.linspace(0, len(recs) - 1, min(n, len(recs))).round().astype(int))
    obj = inp.obj
    mesh = (obj.vertices_for_iou, obj.faces_for_iou) if obj.faces_for_iou is not None else None
    tiles, labels = [], []
    for i in pick:
        r = recs[i]
        frame = frames[(r.scene_id, r.im_id)]
        R, t = r.Rt() if r.success else (None, None)
        tiles.append(
            draw_pose_overlay(
                inp.dataset.load_rgb(frame),
                r.K,
                R,
                t,
                mesh=mesh,
                uv=r.uv_pred,
                cov=r.cov_pred,
                gt_pose=(r.R_gt, r.t_gt),
            )
        )
        labels.append(f"{r.scene_id}/{r.im_id}" + ("" if r.success else " no pose"))
    cv2.imwrite(str(path), contact_sheet(tiles, cols=4, tile_width=320, labels=labels)[:, :, ::-1])
    return path


def _print_summary(a: dict, label: str) -> None:
    """The closing lines: the first run's pose count, ADD(-S) recall and PCK, and its pose confidence."""
    print(
        f"{label}: {a['n_success']}/{a['n_targets']} poses, ADD(-S)<0.1d {a['recall']['ad_0.1d']:.3f}, "
        f"PCK {a['keypoints']['pck_bbox005'] if a['keypoints']['pck_bbox005'] is not None else float('nan'):.3f}"
    )
    c = a.get("confidence") or {}
    if c.get("available"):

        def pct(v):
            return "-" if v is None else f"{v:.1%}"

        ab = c.get("absent")
        print(
            f"pose confidence ({'fitted' if c['fitted'] else 'unfitted chi2 test'}, threshold {c['threshold']:.4g}): "
            f"wrong flagged {pct(c['wrong_flagged'])} of {c['n_wrong']}, correct kept {pct(c['correct_kept'])} "
            f"of {c['n_correct']}, no pose {c['n_no_pose']}"
            + ("" if ab is None else f", absent flagged {pct(ab['flagged'])} of {ab['n_images']}")
        )


def _read_rgb(path: Path):
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not an image")
    return img[:, :, ::-1].copy()
