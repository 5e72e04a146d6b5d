"""Score a BOP'19 results CSV from any method (CosyPose, MegaPose, PVNet, `keyloc evaluate`) against a BOP
dataset: what `keyloc score` runs.

Every number comes from the scoring library (pose_error, recall, keypoint_error, symmetry, bop_csv); this
module reads the files, checks them and lays the results out:

- per estimate and GT instance of its object in the image: ADD, ADI, BOP "ad", MSSD, MSPD, RE, TE, Proj, the
  thesis's ACPD, and VSD (one value per τ) where the dataset has depth;
- BOP'19 average recall exactly as bop_toolkit's eval_bop19_pose.py (recall.py): the top inst_count estimates
  per target, GT validity by visib_gt_min, MSSD at 0.05..0.50 × diameter, MSPD at 5..50 px × 640 / width,
  VSD over τ × θ; overall and per object;
- the thesis's recalls (ADD(-S) < 0.1 d, 5°/5 cm, 2°/2 cm, Proj < 5 px, MSSD < 0.1 d) and DREAM's ADD AUC
  over the model points, over the same target GT instances: each gets the estimate that BOP's greedy matching
  (by score, lowest ADD(-S) first) assigns to it among the target's top inst_count, or counts as a miss.

Units: BOP files are in millimetres (model vertices, models_info.json, scene_gt.json, the CSV's t). They are
converted to metres where they are read, and the report gives mm, px and degrees. The units are checked
rather than trusted, since a wrong unit gives plausible-looking numbers (a diameter in mm with points in m
gives AR_MSSD 0.834 instead of 0.494 on LM-O, all-mm gives AR_MSPD 0.0): the vertices of every model must
span the diameter that models_info.json gives, the objects must have a plausible size for their distance in
the GT, and the CSV's translations must have the GT's scale. Each failed check is a `ScoreInputError`, one
line naming the file (and the line and field for the CSV).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from keyloc.convert.symmetry import MAX_SYM_DISC_STEP, has_symmetries, identity_only, symmetry_transformations
from keyloc.formats.bop_csv import BopEstimate, average_time_per_image, read_bop_csv
from keyloc.pixels import MM_PER_M
from keyloc.score import keypoint_error as ke
from keyloc.score import pose_error as pe
from keyloc.score import recall as rc

if TYPE_CHECKING:
    from keyloc.formats.bop_reader import Dataset

# The vertices' extent may differ a little from models_info's diameter (models_eval is resampled: 0.1 % on
# LM-O); a unit mistake is a factor of 10 or more.
DIAMETER_REL_TOLERANCE = 0.05
# Median ‖t_est‖ / ‖t_gt‖ of a real method is about 1; metres or centimetres written as mm give 0.001 or 0.1.
TRANSLATION_RATIO_RANGE = (0.2, 5.0)
# diameter / distance of a GT object: below 1e-3 it would cover under a pixel, above 10 the camera would sit
# inside it; models_info in metres (or scene_gt in metres) falls outside by a factor of 1000.
SIZE_TO_DISTANCE_RANGE = (1e-3, 10.0)
THESIS_RECALLS = ("ad_0.1d", "add_0.1d", "adi_0.1d", "mssd_0.1d", "proj_5px", "5deg_5cm", "2deg_2cm")
ERROR_COLUMNS = ("add_mm", "adi_mm", "ad_mm", "mssd_mm", "mspd_px", "re_deg", "te_mm", "proj_px", "acpd_mm")


class ScoreInputError(ValueError):
    """An input file that cannot be scored; the message is one line naming the file (and line, field)."""


@dataclass
class ScoringObject:
    """One object's scoring model: the library's Model (metres) and where it came from."""

    obj_id: int
    model: rc.Model
    symmetric: bool
    path: Path


def _short_list(ids) -> str:
    ids = sorted(ids)
    return ", ".join(str(i) for i in ids[:12]) + (f", ... ({len(ids)} in all)" if len(ids) > 12 else "")


def default_models_dir(dataset_root: str | Path) -> Path:
    """DIR/models_eval when present (bop_toolkit computes MSSD, MSPD and VSD on those), else DIR/models."""
    root = Path(dataset_root)
    return root / "models_eval" if (root / "models_eval").is_dir() else root / "models"


def models_info_path(models_dir: Path, dataset_root: Path) -> Path:
    """models_info.json of the models folder, else the dataset's models/models_info.json."""
    for p in (models_dir / "models_info.json", dataset_root / "models" / "models_info.json"):
        if p.exists():
            return p
    raise ScoreInputError(
        f"{models_dir / 'models_info.json'}: missing (it gives the diameters and symmetries)"
    )


def model_obj_ids(models_dir: Path) -> set[int]:
    """Object ids with an obj_%06d.ply in the folder."""
    out = set()
    for p in models_dir.glob("obj_*.ply"):
        try:
            out.add(int(p.stem[4:]))
        except ValueError:
            continue
    return out


def load_scoring_objects(models_dir: Path, info_path: Path, obj_ids: set[int]) -> dict[int, ScoringObject]:
    """The models of obj_ids (vertices and faces, mm → m), their diameters (mm → m) and symmetries.

    Raises ScoreInputError when models_info.json lacks an object or its diameter, or when the vertices do not
    span the diameter it gives (one of the two is not in mm)."""
    import trimesh

    try:
        raw = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ScoreInputError(f"{info_path}: not a readable models_info.json ({e})") from None
    info = {int(k): v for k, v in raw.items()}
    out: dict[int, ScoringObject] = {}
    for obj_id in sorted(obj_ids):
        path = models_dir / f"obj_{obj_id:06d}.ply"
        if obj_id not in info or "diameter" not in info[obj_id]:
            raise ScoreInputError(f"{info_path}: no diameter for object {obj_id}")
        mesh = trimesh.load(str(path), process=False)
        verts_mm = np.asarray(mesh.vertices, np.float64)
        if len(verts_mm) < 2:
            raise ScoreInputError(f"{path}: the model has no vertices to score with")
        d_info = float(info[obj_id]["diameter"])
        d_verts = pe.model_diameter(verts_mm)
        if not abs(d_verts - d_info) <= DIAMETER_REL_TOLERANCE * d_info:
            raise ScoreInputError(
                f"{path}: the vertices span {d_verts:.6g} file units but {info_path} gives diameter {d_info:.6g} "
                f"mm (ratio {d_info / d_verts:.4g}): both must be in millimetres, as BOP defines"
            )
        faces = np.asarray(mesh.faces, np.int64) if len(getattr(mesh, "faces", [])) else None
        symmetric = has_symmetries(info[obj_id])
        syms = (
            symmetry_transformations(info[obj_id], MAX_SYM_DISC_STEP, 1.0 / MM_PER_M)
            if symmetric
            else identity_only()
        )
        model = rc.Model(pts=verts_mm / MM_PER_M, diameter=d_info / MM_PER_M, syms=syms, faces=faces)
        out[obj_id] = ScoringObject(obj_id, model, symmetric, path)
    return out


def load_targets(
    targets_path: Path | None, dataset: Dataset, frames: set[tuple[int, int]]
) -> tuple[list[dict], str]:
    """The BOP targets (scene_id, im_id, obj_id, inst_count) and where they came from.

    targets_path None: DIR/test_targets_bop19.json for the test split when present, else one target per
    object of every GT image with inst_count = its number of GT instances."""
    if (
        targets_path is None
        and dataset.split == "test"
        and (dataset.root / "test_targets_bop19.json").exists()
    ):
        targets_path = dataset.root / "test_targets_bop19.json"
    if targets_path is None:
        targets = []
        for scene_id, im_id in sorted(frames):
            counts: dict[int, int] = {}
            for inst in dataset.frame(scene_id, im_id).instances:
                counts[inst.obj_id] = counts.get(inst.obj_id, 0) + 1
            targets += [
                {"scene_id": scene_id, "im_id": im_id, "obj_id": o, "inst_count": n}
                for o, n in sorted(counts.items())
            ]
        return targets, "every GT instance of the split"
    try:
        targets = json.loads(Path(targets_path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ScoreInputError(f"{targets_path}: not a readable targets file ({e})") from None
    if not isinstance(targets, list):
        raise ScoreInputError(f"{targets_path}: expected a list of {{scene_id, im_id, obj_id, inst_count}}")
    for i, tg in enumerate(targets):
        for key in ("scene_id", "im_id", "obj_id", "inst_count"):
            if not isinstance(tg, dict) or not isinstance(tg.get(key), int):
                raise ScoreInputError(f"{targets_path}: entry {i} lacks an integer {key}")
        if (tg["scene_id"], tg["im_id"]) not in frames:
            raise ScoreInputError(
                f"{targets_path}: entry {i} names scene {tg['scene_id']} image {tg['im_id']}, which is not in "
                f"{dataset.split_dir}"
            )
    return targets, str(targets_path)


def _image_size(frame) -> tuple[int, int]:
    from PIL import Image

    with Image.open(frame.rgb_path) as im:  # reads the header only
        return im.size


def load_scenes(dataset: Dataset, keys: set[tuple[int, int]]) -> tuple[dict[int, rc.BopScene], dict]:
    """recall.BopScene per scene for the images `keys` (GT in metres, visib_fract, K, the image size of the
    scene's first such image) and the bop_reader Frames."""
    scenes: dict[int, rc.BopScene] = {}
    frames = {}
    for scene_id, im_id in sorted(keys):
        fr = dataset.frame(scene_id, im_id)
        frames[(scene_id, im_id)] = fr
        if scene_id not in scenes:
            w, h = _image_size(fr)
            scenes[scene_id] = rc.BopScene(gt={}, K={}, width=w, height=h)
        scenes[scene_id].gt[im_id] = [
            rc.GtInstance(i.obj_id, i.R, i.t, 1.0 if i.visib_fract is None else i.visib_fract)
            for i in fr.instances
        ]
        scenes[scene_id].K[im_id] = fr.K
    return scenes, frames


def check_estimates(
    estimates: list[BopEstimate],
    csv_path: str | Path,
    dataset: Dataset,
    frames: set[tuple[int, int]],
    models_dir: Path,
    obj_ids: set[int],
) -> None:
    """Every estimate names a scene and an image of the dataset and an object with a model."""
    scene_ids = set(dataset.scene_ids())
    for e in estimates:
        if e.scene_id not in scene_ids:
            raise ScoreInputError(
                f"{csv_path} line {e.line}: scene_id {e.scene_id} is not a scene of {dataset.split_dir} "
                f"(it has {_short_list(scene_ids)})"
            )
        if (e.scene_id, e.im_id) not in frames:
            raise ScoreInputError(
                f"{csv_path} line {e.line}: im_id {e.im_id} is not an image of scene {e.scene_id} "
                f"({dataset.split_dir / f'{e.scene_id:06d}' / 'scene_gt.json'})"
            )
        if e.obj_id not in obj_ids:
            raise ScoreInputError(
                f"{csv_path} line {e.line}: obj_id {e.obj_id} has no model in {models_dir} (no "
                f"obj_{e.obj_id:06d}.ply; it has {_short_list(obj_ids)})"
            )


def _matching_gt(e: BopEstimate, scenes: dict[int, rc.BopScene]) -> list[tuple[int, rc.GtInstance]]:
    return [(i, g) for i, g in enumerate(scenes[e.scene_id].gt[e.im_id]) if g.obj_id == e.obj_id]


def check_translation_units(
    estimates: list[BopEstimate], scenes: dict[int, rc.BopScene], csv_path: str | Path
) -> float | None:
    """Median ‖t_est‖ / ‖t_gt‖ (nearest GT instance of the object); ScoreInputError when it is far from 1."""
    ratios = []
    for e in estimates:
        gts = _matching_gt(e, scenes)
        if not gts:
            continue
        g = min((g for _, g in gts), key=lambda g: float(np.linalg.norm(e.t - g.t)))
        n_g = float(np.linalg.norm(g.t))
        if n_g > 0:
            ratios.append(float(np.linalg.norm(e.t)) / n_g)
    if not ratios:
        return None
    med = float(np.median(ratios))
    lo, hi = TRANSLATION_RATIO_RANGE
    if not lo <= med <= hi:
        guess = {-3: " (metres?)", -2: " (decimetres?)", -1: " (centimetres?)", 3: " (micrometres?)"}.get(
            round(math.log10(med)) if med > 0 else 0, ""
        )
        raise ScoreInputError(
            f"{csv_path}: the translations are implausible for these objects: their median length is {med:.3g} "
            f"x the GT's{guess}; BOP results give t in millimetres"
        )
    return med


def check_object_scale(
    objects: dict[int, ScoringObject], scenes: dict[int, rc.BopScene], info_path: Path, dataset: Dataset
) -> None:
    """Each object's diameter over its GT distance lies in SIZE_TO_DISTANCE_RANGE (units agree)."""
    lo, hi = SIZE_TO_DISTANCE_RANGE
    for obj_id, obj in objects.items():
        dists = [
            float(np.linalg.norm(g.t))
            for s in scenes.values()
            for gts in s.gt.values()
            for g in gts
            if g.obj_id == obj_id and np.linalg.norm(g.t) > 0
        ]
        if not dists:
            continue
        ratio = obj.model.diameter / float(np.median(dists))
        if not lo <= ratio <= hi:
            raise ScoreInputError(
                f"{info_path}: object {obj_id}'s diameter ({obj.model.diameter * MM_PER_M:.6g} mm) is {ratio:.3g} x "
                f"its median distance in the GT ({dataset.split_dir}/*/scene_gt.json): the diameters and the "
                "GT translations are not both in millimetres"
            )


def estimate_errors(
    e: BopEstimate, g: rc.GtInstance, K: np.ndarray, obj: ScoringObject, depth=None, vsd_delta: float = 0.015
) -> dict:
    """The per-estimate errors of e against GT instance g, in mm, px and degrees (VSD per τ with depth)."""
    m = obj.model
    add = pe.add(e.R, e.t, g.R, g.t, m.pts)
    adi = pe.adi(e.R, e.t, g.R, g.t, m.pts)
    out = {
        "add_mm": add * MM_PER_M,
        "adi_mm": adi * MM_PER_M,
        "ad_mm": (adi if obj.symmetric else add) * MM_PER_M,
        "mssd_mm": pe.mssd(e.R, e.t, g.R, g.t, m.pts, m.syms) * MM_PER_M,
        "mspd_px": pe.mspd(e.R, e.t, g.R, g.t, K, m.pts, m.syms),
        "re_deg": pe.re(e.R, g.R),
        "te_mm": pe.te(e.t, g.t) * MM_PER_M,
        "proj_px": pe.proj(e.R, e.t, g.R, g.t, K, m.pts),
        "acpd_mm": pe.acpd(e.R, e.t, g.R, g.t, m.pts, m.syms) * MM_PER_M,
    }
    if depth is not None:
        out["vsd"] = pe.vsd(
            e.R, e.t, g.R, g.t, depth, K, vsd_delta, list(rc.VSD_TAUS), True, m.diameter, m.pts, m.faces
        )
    return out


def _recalls(errs: dict, targets, scenes, visib_gt_min: float, n_top: int, objects) -> dict:
    """BOP'19 recalls and ARs of the targets from calc_errors' output (the steps of recall.average_recall)."""
    valid = rc.gt_valid_masks(targets, scenes, visib_gt_min)

    def by_diameter(rec, v):
        return v / objects[rec["obj_id"]].model.diameter

    def by_width(rec, v):
        return v * rc.REFERENCE_WIDTH_PX / scenes[rec["scene_id"]].width

    out: dict = {}
    n_targets = None
    for kind, thresholds, norm in (
        ("mssd", rc.MSSD_THRESHOLDS, by_diameter),
        ("mspd", rc.MSPD_THRESHOLDS, by_width),
    ):
        res = [
            rc.localization_recall(errs[kind], float(th), targets, scenes, valid, n_top, norm)
            for th in thresholds
        ]
        n_targets = res[0]["targets_count"]
        out[f"recalls_{kind}"] = [r["recall"] for r in res]
        out[f"ar_{kind}"] = float(np.mean(out[f"recalls_{kind}"]))
    if "vsd" in errs:
        table = []
        for i_tau in range(len(rc.VSD_TAUS)):
            errs_tau = [dict(x, errors={g: [v[i_tau]] for g, v in x["errors"].items()}) for x in errs["vsd"]]
            table.append(
                [
                    rc.localization_recall(errs_tau, float(th), targets, scenes, valid, n_top)["recall"]
                    for th in rc.VSD_THRESHOLDS
                ]
            )
        out["recalls_vsd"] = table
        out["ar_vsd"] = float(np.mean(table))
        out["ar"] = float(np.mean([out["ar_vsd"], out["ar_mssd"], out["ar_mspd"]]))
    out["n_targets"] = n_targets
    return out


def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], np.float64)
    if v.size == 0:
        return {"mean": None, "median": None, "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "n": int(v.size)}


def _thesis_metrics(pairs, estimates, targets, scenes, objects, visib_gt_min, n_top) -> tuple[dict, dict]:
    """Thesis recalls and DREAM's ADD AUC over the valid target GT instances, overall and per object.

    Each target keeps its top inst_count estimates (n_top), which take valid GT instances greedily by score,
    lowest ADD(-S) / diameter first (recall.match_poses without a threshold); a GT without one is a miss."""
    valid = rc.gt_valid_masks(targets, scenes, visib_gt_min)
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for idx, e in enumerate(estimates):
        by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(idx)
    matched: list[tuple[int, dict | None]] = []  # (obj_id, errors or None) per valid target GT
    for tg in targets:
        s, i, o = int(tg["scene_id"]), int(tg["im_id"]), int(tg["obj_id"])
        n_cur = None if n_top == 0 else (int(tg["inst_count"]) if n_top == -1 else n_top)
        idxs = by_key.get((s, i, o), [])
        ranked = sorted(idxs, key=lambda k: estimates[k].score, reverse=True)[slice(0, n_cur)]
        diameter = objects[o].model.diameter
        errs = [
            {
                "est_id": k,
                "score": estimates[k].score,
                "errors": {
                    gt_id: pairs[(k, gt_id)]["ad_mm"] / MM_PER_M / diameter
                    for gt_id, g in enumerate(scenes[s].gt[i])
                    if g.obj_id == o
                },
            }
            for k in ranked
        ]
        gt_valid = valid[(s, i)]
        got = {m["gt_id"]: m["est_id"] for m in rc.match_poses(errs, math.inf, gt_valid)}
        for gt_id, g in enumerate(scenes[s].gt[i]):
            if g.obj_id == o and gt_valid[gt_id]:
                matched.append((o, pairs[(got[gt_id], gt_id)] if gt_id in got else None))

    def summary(rows: list[tuple[int, dict | None]]) -> dict:
        n = len(rows)

        def recall(pred) -> float | None:
            return sum(1 for o, r in rows if r is not None and pred(o, r)) / n if n else None

        def d_mm(o: int) -> float:
            return objects[o].model.diameter * MM_PER_M

        rec = {
            "ad_0.1d": recall(lambda o, r: r["ad_mm"] < 0.1 * d_mm(o)),
            "add_0.1d": recall(lambda o, r: r["add_mm"] < 0.1 * d_mm(o)),
            "adi_0.1d": recall(lambda o, r: r["adi_mm"] < 0.1 * d_mm(o)),
            "mssd_0.1d": recall(lambda o, r: r["mssd_mm"] < 0.1 * d_mm(o)),
            "proj_5px": recall(lambda o, r: r["proj_px"] < 5.0),
            "5deg_5cm": recall(lambda o, r: r["re_deg"] < 5.0 and r["te_mm"] < 50.0),
            "2deg_2cm": recall(lambda o, r: r["re_deg"] < 2.0 and r["te_mm"] < 20.0),
        }
        add_m = np.array([r["add_mm"] / MM_PER_M if r is not None else np.nan for _, r in rows], np.float64)
        # DREAM's denominator counts frames with >= 4 in-frame keypoints; a pose CSV has none, so every
        # target GT counts (the DOPE/PoseCNN model-point ADD AUC).
        dream = ke.dream_add_auc(add_m, np.full(len(rows), 4))
        return {
            "n_targets": n,
            "n_matched": sum(1 for _, r in rows if r is not None),
            "recall": rec,
            "errors": {k: _stats([r[k] for _, r in rows if r is not None]) for k in ERROR_COLUMNS},
            "dream_add_auc_model_points": dream["add_auc"],
        }

    overall = summary(matched)
    per_obj = {o: summary([x for x in matched if x[0] == o]) for o in sorted({o for o, _ in matched})}
    return overall, per_obj


@dataclass
class _ScoringInputs:
    """The read and checked inputs of one `score_results` run (units in metres)."""

    results_path: Path
    root: Path
    dataset: Dataset
    models_dir: Path
    info_path: Path
    estimates: list[BopEstimate]
    avg_time: float
    targets: list[dict]
    targets_source: str
    keys: set[tuple[int, int]]
    scenes: dict[int, rc.BopScene]
    frame_of: dict
    objects: dict[int, ScoringObject]
    t_ratio: float | None


def _open_dataset(root: Path, split: str | None) -> Dataset:
    """The dataset's split: `split`, else "test" for a BOP dataset that has one (not a keyloc dataset)."""
    from keyloc.formats.bop_reader import Dataset

    if split is None and (root / "test").is_dir() and not (root / "manifest.json").exists():
        split = "test"
    return Dataset(root, split)


def _load_inputs(
    results_path: str | Path,
    dataset_root: str | Path,
    models_dir: str | Path | None,
    targets_path: str | Path | None,
    split: str | None,
) -> _ScoringInputs:
    """Read the CSV, the dataset's targets, scenes and models, and run every input check (module docstring)."""
    results_path = Path(results_path)
    root = Path(dataset_root)
    dataset = _open_dataset(root, split)
    models_dir = Path(models_dir) if models_dir is not None else default_models_dir(root)
    if not models_dir.is_dir():
        raise ScoreInputError(f"{models_dir}: no such models folder (pass --models DIR)")
    info_path = models_info_path(models_dir, root)
    estimates = read_bop_csv(results_path)
    if not estimates:
        raise ScoreInputError(f"{results_path}: no estimates")
    avg_time = average_time_per_image(estimates, results_path)
    frames = set(dataset.frames())
    have_models = model_obj_ids(models_dir)
    check_estimates(estimates, results_path, dataset, frames, models_dir, have_models)
    targets, targets_source = load_targets(Path(targets_path) if targets_path else None, dataset, frames)
    for tg in targets:
        if int(tg["obj_id"]) not in have_models:
            raise ScoreInputError(
                f"{targets_source}: target object {tg['obj_id']} has no model in {models_dir} "
                f"(it has {_short_list(have_models)})"
            )
    keys = {(e.scene_id, e.im_id) for e in estimates} | {
        (int(t["scene_id"]), int(t["im_id"])) for t in targets
    }
    scenes, frame_of = load_scenes(dataset, keys)
    objects = load_scoring_objects(
        models_dir, info_path, {e.obj_id for e in estimates} | {int(t["obj_id"]) for t in targets}
    )
    check_object_scale(objects, scenes, info_path, dataset)
    t_ratio = check_translation_units(estimates, scenes, results_path)
    return _ScoringInputs(
        results_path=results_path,
        root=root,
        dataset=dataset,
        models_dir=models_dir,
        info_path=info_path,
        estimates=estimates,
        avg_time=avg_time,
        targets=targets,
        targets_source=targets_source,
        keys=keys,
        scenes=scenes,
        frame_of=frame_of,
        objects=objects,
        t_ratio=t_ratio,
    )


def _depth_loader(inp: _ScoringInputs) -> Callable[[int, int], np.ndarray]:
    """depth_of(scene_id, im_id) in metres, keeping the last image (estimates and targets come image by image)."""
    depth_cache: dict[tuple[int, int], np.ndarray] = {}

    def depth_of(scene_id: int, im_id: int) -> np.ndarray:
        k = (scene_id, im_id)
        if k not in depth_cache:
            depth_cache.clear()  # estimates and targets come image by image: keep one depth image
            depth_cache[k] = inp.dataset.load_depth(inp.frame_of[k]).astype(np.float64)
        return depth_cache[k]

    return depth_of


def _bop_errors(
    inp: _ScoringInputs,
    n_top: int,
    depth_of: Callable[[int, int], np.ndarray] | None,
    vsd_delta_m: float,
) -> dict[str, list[dict]]:
    """BOP'19's per-target errors (recall.calc_errors): MSSD, MSPD, and VSD when `depth_of` is given."""
    models = {o: obj.model for o, obj in inp.objects.items()}
    errs = {
        kind: rc.calc_errors(kind, inp.estimates, inp.targets, inp.scenes, models, n_top)
        for kind in ("mssd", "mspd")
    }
    if depth_of is not None:
        errs["vsd"] = rc.calc_errors(
            "vsd", inp.estimates, inp.targets, inp.scenes, models, n_top, depth_of, vsd_delta_m, rc.VSD_TAUS
        )
    return errs


def _kept_estimates(estimates: list[BopEstimate], mssd_errs: list[dict]) -> set[int]:
    """Indices of the estimates BOP kept (the top inst_count of their target): calc_errors' est_id indexes
    the estimates of one (scene, image, object) in file order."""
    per_key: dict[tuple[int, int, int], list[int]] = {}
    for idx, e in enumerate(estimates):
        per_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(idx)
    return {per_key[(x["scene_id"], x["im_id"], x["obj_id"])][x["est_id"]] for x in mssd_errs}


def _estimate_rows(
    inp: _ScoringInputs,
    kept: set[int],
    depth_of: Callable[[int, int], np.ndarray] | None,
    vsd_delta_m: float,
) -> tuple[dict[tuple[int, int], dict], list[dict]]:
    """Per-estimate errors against every GT instance of the object in the image (no shortcuts: the values
    bop_toolkit's pose_error functions give): {(estimate index, gt_id): errors} and the report's rows."""
    pairs: dict[tuple[int, int], dict] = {}
    rows = []
    for idx, e in enumerate(inp.estimates):
        scene = inp.scenes[e.scene_id]
        obj = inp.objects[e.obj_id]
        gts = _matching_gt(e, inp.scenes)
        depth = depth_of(e.scene_id, e.im_id) if depth_of is not None and gts else None
        base = {
            "line": e.line,
            "scene_id": e.scene_id,
            "im_id": e.im_id,
            "obj_id": e.obj_id,
            "score": e.score,
            "kept": int(idx in kept),
            "symmetric": int(obj.symmetric),
            "diameter_mm": obj.model.diameter * MM_PER_M,
        }
        if not gts:
            rows.append(dict(base, gt_id=None, gt_visib_fract=None))
            continue
        for gt_id, g in gts:
            pairs[(idx, gt_id)] = estimate_errors(e, g, scene.K[e.im_id], obj, depth, vsd_delta_m)
            rows.append(dict(base, gt_id=gt_id, gt_visib_fract=g.visib_fract, **pairs[(idx, gt_id)]))
    return pairs, rows


def _per_object(
    inp: _ScoringInputs, errs: dict, thesis_per_obj: dict, visib_gt_min: float, n_top: int
) -> dict[int, dict]:
    """The report's per_object: BOP'19 AR over each object's targets and its thesis recalls."""
    per_object = {}
    for o in sorted({int(t["obj_id"]) for t in inp.targets}):
        sub = [t for t in inp.targets if int(t["obj_id"]) == o]
        r = _recalls(errs, sub, inp.scenes, visib_gt_min, n_top, inp.objects)
        th = thesis_per_obj.get(o, {})
        per_object[o] = {
            "n_targets": r["n_targets"],
            "n_estimates": sum(1 for e in inp.estimates if e.obj_id == o),
            "ar_mssd": r["ar_mssd"],
            "ar_mspd": r["ar_mspd"],
            **({"ar_vsd": r["ar_vsd"], "ar": r["ar"]} if "ar_vsd" in r else {}),
            "recall": th.get("recall"),
            "dream_add_auc_model_points": th.get("dream_add_auc_model_points"),
        }
    return per_object


def _settings(
    n_top: int, visib_gt_min: float, scenes: dict[int, rc.BopScene], with_depth: bool, vsd_delta_m: float
) -> dict:
    """The report's settings: what was scored how (thresholds, widths, VSD)."""
    return {
        "n_top": n_top,
        "visib_gt_min": visib_gt_min,
        "mssd_thresholds_diameter": rc.MSSD_THRESHOLDS.tolist(),
        "mspd_thresholds_px_at_640": rc.MSPD_THRESHOLDS.tolist(),
        "reference_width_px": rc.REFERENCE_WIDTH_PX,
        "image_width_px": {s: sc.width for s, sc in scenes.items()},
        "max_sym_disc_step": MAX_SYM_DISC_STEP,
        "vsd": with_depth,
        "vsd_delta_mm": vsd_delta_m * MM_PER_M if with_depth else None,
        "vsd_taus_diameter": rc.VSD_TAUS.tolist() if with_depth else None,
        "vsd_thresholds": rc.VSD_THRESHOLDS.tolist() if with_depth else None,
    }


def score_results(
    results_path: str | Path,
    dataset_root: str | Path,
    models_dir: str | Path | None = None,
    targets_path: str | Path | None = None,
    split: str | None = None,
    n_top: int = -1,
    visib_gt_min: float = -1,
    vsd: bool = True,
    vsd_delta_m: float = rc.VSD_DELTA_M,
) -> dict:
    """Score a BOP'19 results CSV against a BOP dataset. Returns the report (see module docstring): settings,
    "bop19" (AR and recalls), "per_object", "thesis", "dream" and "estimates" (per-estimate errors).

    Raises ScoreInputError (or bop_csv.BopCsvError, bop_reader.DatasetError) with a one-line message."""
    inp = _load_inputs(results_path, dataset_root, models_dir, targets_path, split)
    with_depth = vsd and all(inp.frame_of[k].depth_path is not None for k in inp.keys)
    depth_of = _depth_loader(inp) if with_depth else None
    errs = _bop_errors(inp, n_top, depth_of, vsd_delta_m)
    kept = _kept_estimates(inp.estimates, errs["mssd"])
    pairs, rows = _estimate_rows(inp, kept, depth_of, vsd_delta_m)

    bop = _recalls(errs, inp.targets, inp.scenes, visib_gt_min, n_top, inp.objects)
    thesis, thesis_per_obj = _thesis_metrics(
        pairs, inp.estimates, inp.targets, inp.scenes, inp.objects, visib_gt_min, n_top
    )
    per_object = _per_object(inp, errs, thesis_per_obj, visib_gt_min, n_top)
    return {
        "format": "keyloc.score",
        "version": 1,
        "results": str(inp.results_path),
        "dataset": str(inp.root),
        "split": inp.dataset.split,
        "models": str(inp.models_dir),
        "models_info": str(inp.info_path),
        "targets": inp.targets_source,
        "units": {"length": "mm", "angle": "deg", "pixel": "px"},
        "settings": _settings(n_top, visib_gt_min, inp.scenes, with_depth, vsd_delta_m),
        "checks": {"median_t_over_gt_t": inp.t_ratio},
        "n_estimates": len(inp.estimates),
        "n_estimates_kept": len(kept),
        "average_time_per_image_s": inp.avg_time,
        "bop19": bop,
        "per_object": per_object,
        "thesis": {k: thesis[k] for k in ("n_targets", "n_matched", "recall", "errors")},
        "dream": {"add_auc_model_points": thesis["dream_add_auc_model_points"]},
        "estimates": rows,
    }


def _fmt(v, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def report_markdown(rep: dict) -> str:
    """The report's summary as markdown: BOP AR, per object, thesis recalls and mean errors."""
    b = rep["bop19"]
    has_vsd = "ar_vsd" in b
    lines = [
        "# keyloc score",
        "",
        f"Results `{rep['results']}` against `{rep['dataset']}` (split {rep['split']}), models `{rep['models']}`, "
        f"targets: {rep['targets']}. {rep['n_estimates']} estimates, {rep['n_estimates_kept']} kept (top "
        f"inst_count per target), {b['n_targets']} target instances. Lengths in mm.",
        "",
        "## BOP'19 average recall",
        "",
        "| AR_MSSD | AR_MSPD |" + (" AR_VSD | AR |" if has_vsd else ""),
        "|---|---|" + ("---|---|" if has_vsd else ""),
        f"| {_fmt(b['ar_mssd'])} | {_fmt(b['ar_mspd'])} |"
        + (f" {_fmt(b['ar_vsd'])} | {_fmt(b['ar'])} |" if has_vsd else ""),
        "",
        "## Per object",
        "",
        "| obj_id | targets | estimates | AR_MSSD | AR_MSPD |"
        + (" AR_VSD |" if has_vsd else "")
        + " ADD(-S) < 0.1 d |",
        "|---|---|---|---|---|" + ("---|" if has_vsd else "") + "---|",
    ]
    for o, r in rep["per_object"].items():
        ad = (r["recall"] or {}).get("ad_0.1d")
        lines.append(
            f"| {o} | {r['n_targets']} | {r['n_estimates']} | {_fmt(r['ar_mssd'])} | {_fmt(r['ar_mspd'])} |"
            + (f" {_fmt(r['ar_vsd'])} |" if has_vsd else "")
            + f" {_fmt(ad)} |"
        )
    t = rep["thesis"]
    lines += [
        "",
        "## Thesis and DREAM metrics (each target GT instance with its matched estimate; none = miss)",
        "",
        "| " + " | ".join(THESIS_RECALLS) + " | DREAM ADD AUC (model points) |",
        "|" + "---|" * (len(THESIS_RECALLS) + 1),
        "| "
        + " | ".join(_fmt(t["recall"][k]) for k in THESIS_RECALLS)
        + f" | {_fmt(rep['dream']['add_auc_model_points'])} |",
        "",
        "| error | mean | median | n |",
        "|---|---|---|---|",
    ]
    for k, s in t["errors"].items():
        lines.append(f"| {k} | {_fmt(s['mean'], 3)} | {_fmt(s['median'], 3)} | {s['n']} |")
    lines += ["", "Per-estimate errors: errors.csv. Everything: score.json.", ""]
    return "\n".join(lines)


def write_report(out_dir: str | Path, rep: dict) -> list[Path]:
    """REPORT/score.json (everything but the per-estimate rows), errors.csv (one row per estimate and GT
    instance; VSD per τ as vsd_tau_0.05 ...), report.md. Returns the written paths."""
    from keyloc.score.evaluate import clean_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = {k: v for k, v in rep.items() if k != "estimates"}
    p_json = out / "score.json"
    p_json.write_text(json.dumps(clean_json(summary), indent=1, allow_nan=False))
    taus = [f"vsd_tau_{tau:.2f}" for tau in rc.VSD_TAUS] if rep["settings"]["vsd"] else []
    cols = [
        "line",
        "scene_id",
        "im_id",
        "obj_id",
        "score",
        "kept",
        "gt_id",
        "symmetric",
        "diameter_mm",
        "gt_visib_fract",
        *ERROR_COLUMNS,
        *taus,
    ]
    p_csv = out / "errors.csv"
    with open(p_csv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rep["estimates"]:
            vals = dict(r)
            for name, v in zip(taus, r.get("vsd") or []):
                vals[name] = v
            w.writerow(
                [
                    "" if vals.get(c) is None else (repr(vals[c]) if isinstance(vals[c], float) else vals[c])
                    for c in cols
                ]
            )
    p_md = out / "report.md"
    p_md.write_text(report_markdown(rep))
    return [p_json, p_csv, p_md]
