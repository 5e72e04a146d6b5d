"""Data of the LM-O experiments: keypoint sets, the render cache (train / held-out / calibration renders) and the
real LM-O targets, all for one object.

Renders (keyloc.control: randomize.sample_frame + groundtruth.render_frame, in this process) use LM-O's
camera, upright views (LM-O's objects stand on a table: the camera is 5-85 deg above the model's x-y plane,
like the test poses' 8-88 deg), distances 0.5-1.25 m (the test set's 0.54-1.24 m), real background photos
(shared/data/backgrounds, picked folder first) mixed with procedural ones, the *other* LM-O models as
distractors (clutter like the real scene) and occluders in front of the object. Keypoint ground truth is
rendered once for the union of all keypoint sets (every seeder and the localiser's box points), so the three
seeders train on the same images.

The cache lives under runs/ (never in the repository): DIR/<split>/%06d.png + %06d.npz (K, R, t, prior R/t,
uv [P, 2], vis [P], bbox_obj, px_count_all) and DIR/points.json (the union's layout). A finished frame has its
npz; a rerun renders only the missing ones.

The prior (the stand-in for robot kinematics) is keyloc.control.randomize.sample_prior: R_prior =
exp(θ a) R with a uniform on the sphere and θ ~ U[0, 5°], t_prior = t + d with d uniform in a 2 cm ball. Renders
draw it in sample_frame; real photos draw it with the same function from a per-image seed (PRIOR_SEED, im_id).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

OBJECTS = {"ape": 1, "can": 5, "duck": 9}
NAMES = {v: k for k, v in OBJECTS.items()}
LMO_IDS = (1, 5, 6, 8, 9, 10, 11, 12)
SEEDERS = ("surf", "random", "fps")
N_KEYPOINTS = 10
PRIOR_SEED = 424242
SPLIT_SEEDS = {"train": 0, "held": 1000, "calib": 2000}


def find_shared_data(repo: Path | None = None) -> Path | None:
    """/work/shared/data or ../shared/data beside the repository (like tests/conftest.py), else None."""
    repo = repo or Path(__file__).resolve().parents[1]
    for p in (Path(os.environ.get("KEYLOC_SHARED_DATA", "/nonexistent")), repo.parent / "shared" / "data"):
        if (p / "lmo_bop_subset").is_dir():
            return p
    p = Path("/work/shared/data")
    return p if (p / "lmo_bop_subset").is_dir() else None


def lmo_root(shared: Path) -> Path:
    return shared / "lmo_bop_subset"


def model_path(shared: Path, obj_id: int) -> Path:
    return lmo_root(shared) / "models" / f"obj_{obj_id:06d}.ply"


def render_config(shared: Path, obj_id: int, split: str, mesh):
    """The randomization of the renders of `obj_id` (module doc); held-out renders get more occluders."""
    from keyloc.control.randomize import RandomizationConfig, for_mesh

    others = tuple(str(model_path(shared, i)) for i in LMO_IDS if i != obj_id)
    cfg = RandomizationConfig(
        rotation_mode="upright",
        elevation_range_deg=(5.0, 85.0),
        upright_roll_range_deg=(-15.0, 15.0),
        distance_range_m=(0.5, 1.25),
        max_truncation=0.1,
        background_mode="mixed",
        background_dir=str(shared / "backgrounds"),
        photo_probability=0.8,
        n_distractors_range=(2, 6),
        distractor_meshes=others,
        distractor_mesh_probability=0.8,
        distractor_size_range_diameters=(0.6, 1.6),
        occluder_probability=0.6 if split == "held" else 0.5,
        n_occluders_range=(1, 2),
        ambient_range=(0.2, 0.6),
    )
    return for_mesh(cfg, mesh)


# ---------------------------------------------------------------------------------------------- keypoints


def keypoint_sets(
    shared: Path, obj_id: int, out_dir: Path, renderer=None, seeders: tuple[str, ...] = SEEDERS
) -> dict[str, dict]:
    """{seeder: keypoint-set JSON} for SEEDERS (N_KEYPOINTS each, seed 0), written to out_dir/<seeder>.json
    (read back when already there, so every piece of a run uses the same sets)."""
    from keyloc.generate.seed import seed_keypoints
    from keyloc.keypoints import save_keypoints

    out_dir.mkdir(parents=True, exist_ok=True)
    loaded = None
    sets = {}
    for method in seeders:
        p = out_dir / f"{method}.json"
        if not p.exists():
            loaded = loaded or loaded_mesh(shared, obj_id)
            ks = seed_keypoints(loaded, method, N_KEYPOINTS, seed=0, renderer=renderer)
            save_keypoints(ks, p)
        sets[method] = json.loads(p.read_text())
    return sets


def union_points(sets: dict[str, dict], loc_points: np.ndarray) -> tuple[np.ndarray, dict[str, list[int]]]:
    """All 3D points whose ground truth the cache holds, and the index range of each set ("loc" = localiser)."""
    xyz = [np.asarray(loc_points, np.float64)]
    layout = {"loc": list(range(len(loc_points)))}
    n = len(loc_points)
    for name in sets:
        p = np.array([k["xyz"] for k in sets[name]["keypoints"]], np.float64)
        layout[name] = list(range(n, n + len(p)))
        xyz.append(p)
        n += len(p)
    return np.vstack(xyz), layout


_LOADED: dict = {}


def loaded_mesh(shared: Path, obj_id: int):
    """keyloc.mesh.load_mesh of an LM-O model (mm -> m), loaded once per process (ASCII PLY parsing and
    the exact diameter take seconds)."""
    from keyloc.mesh import load_mesh

    key = str(model_path(shared, obj_id))
    if key not in _LOADED:
        _LOADED[key] = load_mesh(key, "mm")
    return _LOADED[key]


def object_geometry(shared: Path, obj_id: int):
    """(LoadedMesh, sphere centre, radius, localiser points [9, 3]) in metres, model frame."""
    from keyloc.convert.crop import bounding_sphere, box_corners
    from nn_server.localize import localizer_points

    loaded = loaded_mesh(shared, obj_id)
    c, r = bounding_sphere(loaded.mesh.vertices)
    return loaded, c, r, localizer_points(c, box_corners(loaded.mesh.vertices))


# ---------------------------------------------------------------------------------------------- renders


def render_cache(
    shared: Path,
    obj_id: int,
    cache: Path,
    counts: dict[str, int],
    log=print,
    renderer=None,
    seeders: tuple[str, ...] = SEEDERS,
) -> dict:
    """Render (or complete) the cache of `obj_id`: counts = {split: n}. Returns {"layout", "seconds"}."""
    import cv2

    from keyloc.control.groundtruth import render_frame
    from keyloc.control.randomize import sample_frame
    from keyloc.render.renderer import Renderer

    cv2.setNumThreads(1)
    loaded, _c, _r, loc = object_geometry(shared, obj_id)
    own = renderer is None
    renderer = renderer or Renderer(640, 480)
    t0 = time.perf_counter()
    try:
        pj = cache / "points.json"
        if pj.exists():  # the cache's layout is fixed by its first run (renders hold its points' GT)
            xyz, layout = points_layout(cache)
        else:
            sets = keypoint_sets(shared, obj_id, cache / "keypoints", renderer, seeders)
            xyz, layout = union_points(sets, loc)
            pj.write_text(json.dumps({"xyz": xyz.tolist(), "layout": layout}))
        for split, n in counts.items():
            cfg = render_config(shared, obj_id, split, loaded.mesh)
            d = cache / split
            d.mkdir(parents=True, exist_ok=True)
            todo = [i for i in range(n) if not (d / f"{i:06d}.npz").exists()]
            for j, i in enumerate(todo):
                fp = sample_frame(cfg, SPLIT_SEEDS[split], i)
                g = render_frame(
                    renderer, fp, loaded.mesh, xyz, obj_id=obj_id, background_dir=cfg.background_dir
                )
                inst = g.instances[0]
                cv2.imwrite(str(d / f"{i:06d}.png"), g.rgb[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
                tmp = d / f".{i:06d}.tmp.npz"
                pose_gt = {k: getattr(inst, k) for k in ("R", "t", "prior_R", "prior_t", "uv", "vis")}
                np.savez(
                    tmp,
                    K=g.K,
                    **pose_gt,
                    bbox_obj=np.asarray(inst.bbox_obj, np.float64),
                    px_count_all=float(inst.px_count_all),
                    visib_fract=float(inst.visib_fract),
                )
                os.replace(tmp, d / f"{i:06d}.npz")
                if (j + 1) % 25 == 0 or j + 1 == len(todo):
                    log(
                        f"  render {NAMES.get(obj_id, obj_id)} {split}: {j + 1}/{len(todo)} "
                        f"({time.perf_counter() - t0:.0f} s)"
                    )
    finally:
        if own:
            renderer.close()
    return {"layout": layout, "seconds": time.perf_counter() - t0}


@dataclasses.dataclass
class Frame:
    """One cached render or one real target: the image and every ground truth the evaluation needs."""

    key: tuple[int, int]  # (scene_id, im_id); renders use scene -1 (train), -2 (held), -3 (calib)
    rgb_path: Path
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    prior_R: np.ndarray
    prior_t: np.ndarray
    uv: np.ndarray  # [P, 2] union points (renders) or [K, 2] (real: per keypoint set, see real_targets)
    vis: np.ndarray
    bbox_obj: np.ndarray
    px_count_all: float
    visib_fract: float
    _rgb: np.ndarray | None = None

    def rgb(self) -> np.ndarray:
        import cv2

        if self._rgb is None:
            im = cv2.imread(str(self.rgb_path), cv2.IMREAD_COLOR)
            self._rgb = np.ascontiguousarray(im[:, :, ::-1])
        return self._rgb


SPLIT_SCENE = {"train": -1, "held": -2, "calib": -3}


def load_cache(cache: Path, split: str, n: int | None = None, keep_images: bool = True) -> list[Frame]:
    d = cache / split
    files = sorted(d.glob("[0-9]*.npz"))
    if n is not None:
        files = files[:n]
    out = []
    for f in files:
        z = np.load(f)
        fr = Frame(
            (SPLIT_SCENE[split], int(f.stem)),
            f.with_suffix(".png"),
            z["K"],
            z["R"],
            z["t"],
            z["prior_R"],
            z["prior_t"],
            z["uv"],
            z["vis"],
            z["bbox_obj"],
            float(z["px_count_all"]),
            float(z["visib_fract"]),
        )
        if keep_images:
            fr.rgb()
        out.append(fr)
    return out


def points_layout(cache: Path) -> tuple[np.ndarray, dict[str, list[int]]]:
    d = json.loads((cache / "points.json").read_text())
    return np.asarray(d["xyz"], np.float64), d["layout"]


# ---------------------------------------------------------------------------------------------- real photos


def real_prior(R: np.ndarray, t: np.ndarray, im_id: int, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
    """The prior pose of a real target: the same error model as the renders (randomize.sample_prior), drawn
    from the seed (PRIOR_SEED, im_id, obj_id) so every run sees the same priors."""
    from keyloc.control.randomize import RandomizationConfig, sample_prior

    rng = np.random.default_rng(np.random.SeedSequence([PRIOR_SEED, int(im_id), int(obj_id)]))
    Rp, tp, _ = sample_prior(RandomizationConfig(), rng, np.asarray(R), np.asarray(t))
    return Rp, tp


def real_targets(
    shared: Path, obj_id: int, xyz: np.ndarray, renderer=None, limit: int | None = None
) -> list[Frame]:
    """The BOP'19 targets of `obj_id` in the LM-O subset (test_targets_bop19.json; the first GT instance of the
    object per image), with keypoint ground truth for the points xyz: uv projected with the GT pose and vis from
    renders of the 8 annotated objects (bop_reader.render_visibility; "visible" is 4, unknown, there because the
    unannotated benchvise may hide a point)."""
    from keyloc.formats.bop_reader import Dataset, render_visibility
    from keyloc.render.renderer import Renderer

    root = lmo_root(shared)
    ds = Dataset(root, "test")
    targets = json.loads((root / "test_targets_bop19.json").read_text())
    meshes = {i: loaded_mesh(shared, i).mesh for i in LMO_IDS}
    own = renderer is None
    renderer = renderer or Renderer(640, 480)
    out = []
    try:
        for tg in targets:
            if int(tg["obj_id"]) != obj_id:
                continue
            if limit is not None and len(out) >= limit:
                break
            fr = ds.frame(int(tg["scene_id"]), int(tg["im_id"]))
            inst = next(i for i in fr.instances if i.obj_id == obj_id)
            vis = render_visibility(fr, meshes, {obj_id: xyz}, renderer)[inst.gt_id]
            Rp, tp = real_prior(inst.R, inst.t, fr.im_id, obj_id)
            out.append(
                Frame(
                    (fr.scene_id, fr.im_id),
                    Path(fr.rgb_path),
                    fr.K,
                    inst.R,
                    inst.t,
                    Rp,
                    tp,
                    vis[0],
                    vis[2],
                    np.asarray(inst.bbox_obj, np.float64),
                    float(inst.px_count_all),
                    float(inst.visib_fract),
                )
            )
    finally:
        if own:
            renderer.close()
    return out


# ---------------------------------------------------------------------------------------------- augmentation


def kinect_like(image: np.ndarray, rng: np.random.Generator, p: float = 0.7) -> np.ndarray:
    """Degrade a render toward a Kinect v1 colour image, with probability p: optical blur (Gaussian σ ~ U[0.3,
    1.3] px), colour balance (per-channel gain ~ U[0.85, 1.15]), gamma ~ U[0.8, 1.25] and sensor noise (σ ~
    U[1, 6] grey levels). nn_server's photometric augmentation (noise, dropout, brightness/contrast, blur)
    runs after it, on the network input."""
    import cv2

    if rng.random() >= p:
        return image
    x = image.astype(np.float32)
    s = float(rng.uniform(0.3, 1.3))
    x = cv2.GaussianBlur(x, (0, 0), s)
    x = x * rng.uniform(0.85, 1.15, size=3).astype(np.float32)
    x = 255.0 * np.power(np.clip(x / 255.0, 0, 1), float(rng.uniform(0.8, 1.25)))
    x = x + rng.normal(0.0, float(rng.uniform(1.0, 6.0)), size=x.shape).astype(np.float32)
    return np.clip(x, 0, 255).astype(np.uint8)
