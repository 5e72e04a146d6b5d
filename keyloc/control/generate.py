"""`keyloc generate`: render a randomized BOP dataset with parallel workers, resumably and deterministically.

- Frame i is `sample_frame(config, seed, i)` rendered by whichever worker takes it: its bytes depend on
  (seed, i) only, so 1 worker, 2 workers and a run resumed with another worker count give the same files.
- Workers are separate processes (multiprocessing "spawn", so each starts clean and sets its thread counts
  before Mesa or OpenCV load), each with one Renderer reused for all its frames. torch is never imported.
  `workers=1` renders in the calling process (no start-up cost).
- Resumable: a frame is finished once its record is written (bop_writer); a rerun renders only the frames
  without one and clears temporary files left by a killed run. A rerun with a different seed, config, mesh or
  keypoints is refused (its frames would not match); a rerun with a larger n extends the dataset.
- The output folder: new, empty, or a keyloc dataset of the same identity (its manifest.json, written first).
  Anything else is refused before a byte is written: a file, a non-empty folder without a manifest, and a
  folder inside another dataset (a keyloc or BOP dataset root above it), e.g. another dataset's train/.
- The mesh must have a plausible diameter (keyloc.mesh.PLAUSIBLE_DIAMETER_M) unless `force_size`.
- Progress: a tqdm bar with frames/s and ETA on stderr.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from keyloc.control.randomize import RandomizationConfig, for_mesh, sample_frame
from keyloc.formats.bop_writer import DEPTH_SCALE, FRAMES_PER_SCENE, DatasetWriter, scene_and_image
from keyloc.render.gl import one_thread_env

if TYPE_CHECKING:
    from keyloc.mesh import LoadedMesh

KEYLOC_DATASET_FORMAT = "keyloc.dataset"


class GenerateError(RuntimeError):
    """The dataset cannot be generated as asked (bad inputs, or DIR holds a different dataset)."""


def set_thread_env(overwrite: bool = False) -> None:
    """Thread counts for a renderer process (one per library, keyloc.render.gl.THREAD_VARS: spinning worker
    threads of llvmpipe, OpenMP and BLAS slow co-located processes down) and the GL platform default; call
    before OpenGL/OpenCV are imported."""
    one_thread_env(overwrite=overwrite, keyloc_threads=False)


def keyloc_version() -> str:
    try:
        from importlib.metadata import version

        return version("keyloc")
    except Exception:
        return "0+unknown"


@dataclass
class Job:
    """Everything a worker needs (picklable)."""

    mesh_path: str
    units: str
    keypoints_xyz: list[list[float]]
    config: dict
    seed: int
    out: str
    split: str
    obj_id: int
    antialias: bool


def load_keypoints_file(path: str | Path, loaded_mesh) -> tuple[dict, np.ndarray]:
    """The keypoint-set file's canonical JSON and its (K, 3) xyz in metres, validated against the mesh (hash,
    scale, on-surface distance) by the Generate flow's keypoints_file module."""
    from keyloc.keypoints import KeypointFileError, load_keypoints

    try:
        ks = load_keypoints(path, loaded_mesh)
    except KeypointFileError as e:
        raise GenerateError(f"{path}: {e}") from None
    if len(ks.keypoints) == 0:
        raise GenerateError(f"{path}: no keypoints")
    return ks.to_json(), ks.xyz


# ---------------------------------------------------------------------------------------------------------
# worker side

_W: dict = {}


def _worker_init(job: Job, overwrite_env: bool = True) -> None:
    """Set up this process to render `job`. Pool workers overwrite the thread settings (they start clean);
    the calling process (workers=1) only fills in unset ones, which apply if GL/OpenCV are not loaded yet."""
    set_thread_env(overwrite=overwrite_env)
    import cv2

    cv2.setNumThreads(1)
    from keyloc.mesh import load_mesh
    from keyloc.render.renderer import Renderer

    cfg = RandomizationConfig.from_json(job.config)
    _W.clear()
    _W.update(
        job=job,
        config=cfg,
        mesh=load_mesh(job.mesh_path, job.units).mesh,
        kp=np.asarray(job.keypoints_xyz, dtype=np.float64),
        renderer=Renderer(cfg.width, cfg.height),
        writer=DatasetWriter(job.out, job.split),
    )


def render_index(index: int) -> int:
    """Render and write frame `index` (in a worker after _worker_init). Returns the index."""
    from keyloc.control.groundtruth import render_frame

    job: Job = _W["job"]
    cfg: RandomizationConfig = _W["config"]
    params = sample_frame(cfg, job.seed, index)
    gt = render_frame(
        _W["renderer"],
        params,
        _W["mesh"],
        _W["kp"],
        obj_id=job.obj_id,
        background_dir=cfg.background_dir,
        antialias=job.antialias,
    )
    _W["writer"].write_frame(index, gt, params.to_json())
    return index


def _worker_close() -> None:
    r = _W.pop("renderer", None)
    if r is not None:
        r.close()


# ---------------------------------------------------------------------------------------------------------
# main side


def _is_keyloc_manifest(path: Path) -> bool:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(d, dict) and str(d.get("format", "")).startswith("keyloc.")


def _dataset_root_above(path: Path) -> Path | None:
    """The nearest folder strictly above `path` that is a dataset root: a keyloc dataset or pool (a manifest.json
    whose format is keyloc's) or a BOP dataset (camera.json beside models/)."""
    for parent in path.resolve().parents:
        if _is_keyloc_manifest(parent / "manifest.json") or (
            (parent / "camera.json").is_file() and (parent / "models").is_dir()
        ):
            return parent
    return None


def check_out_folder(out: Path) -> None:
    """The output-folder rules of the module docstring, except the identity check (done on the manifest)."""
    if out.exists() and not out.is_dir():
        raise GenerateError(f"--out {out} is a file, not a folder; choose a new or empty folder")
    above = _dataset_root_above(out)
    if above is not None:
        raise GenerateError(
            f"--out {out} is inside the dataset {above}; a dataset cannot hold another one, choose a folder outside it"
        )
    if out.is_dir() and not (out / "manifest.json").exists() and any(out.iterdir()):
        raise GenerateError(
            f"--out {out} is not empty and holds no keyloc dataset (no manifest.json); "
            "choose a new or empty folder"
        )


def _clear_temporaries(split_dir: Path) -> int:
    n = 0
    if not split_dir.is_dir():
        return 0
    for dirpath, _dirs, files in os.walk(split_dir):
        for f in files:
            if f.startswith(".") and f.endswith(".tmp"):
                os.unlink(os.path.join(dirpath, f))
                n += 1
    return n


def _load_inputs(
    mesh: str | Path, keypoints: str | Path, units: str, force_size: bool
) -> tuple[LoadedMesh, dict, np.ndarray]:
    """The mesh (checked for a plausible size unless `force_size`) and its keypoint set (JSON, (K, 3) xyz)."""
    from keyloc.mesh import MeshLoadError, check_plausible_size, load_mesh

    try:
        lm = load_mesh(mesh, units)
        check_plausible_size(lm, force=force_size)
    except MeshLoadError as e:
        raise GenerateError(str(e)) from None
    kp_json, kp_xyz = load_keypoints_file(keypoints, lm)
    return lm, kp_json, kp_xyz


def _dataset_identity(
    seed: int,
    cfg: RandomizationConfig,
    lm: LoadedMesh,
    kp_json: dict,
    split: str,
    obj_id: int,
    antialias: bool,
) -> dict:
    """What makes two runs the same dataset: a rerun with another identity is refused."""
    return {
        "seed": int(seed),
        "randomization": cfg.to_json(),
        "mesh_sha256": lm.sha256,
        "units": lm.units_chosen,
        "keypoints_sha256": kp_json["sha256"],
        "split": split,
        "obj_id": obj_id,
        "antialias": bool(antialias),
    }


def _frame_count(out: Path, identity: dict, n: int) -> int:
    """n, or the existing dataset's n_frames if larger; refuses an existing dataset of another identity."""
    manifest_path = out / "manifest.json"
    if not manifest_path.exists():
        return n
    old = json.loads(manifest_path.read_text())
    if old.get("format") != KEYLOC_DATASET_FORMAT or old.get("identity") != identity:
        diff = sorted(k for k in identity if (old.get("identity") or {}).get(k) != identity[k])
        raise GenerateError(
            f"{out} holds a different dataset (differs in: {', '.join(diff) or 'format'}); "
            "choose another --out or delete it"
        )
    return max(n, int(old.get("n_frames", 0)))


def _manifest(
    mesh: str | Path, lm: LoadedMesh, identity: dict, n_total: int, seed: int, split: str, obj_id: int
) -> dict:
    """manifest.json: the dataset's identity, objects, conventions and units."""
    return {
        "format": KEYLOC_DATASET_FORMAT,
        "version": 1,
        "keyloc_version": keyloc_version(),
        "split": split,
        "n_frames": n_total,
        "frames_per_scene": FRAMES_PER_SCENE,
        "seed": int(seed),
        "identity": identity,
        "objects": {
            str(obj_id): {
                "mesh_path": str(mesh),
                "mesh_sha256": lm.sha256,
                "units_in_file": lm.units_chosen,
                "keypoints": f"keypoints/obj_{obj_id:06d}.json",
            }
        },
        "conventions": {
            "camera": "OpenCV: x right, y down, z forward; pixel (u, v) = (column, row), integers at pixel centres",
            "pose": "cam_R_m2c, cam_t_m2c: x_cam = R x_model + t (T_cam_model)",
            "models": "input mesh frame, not re-centred (BOP models are centred on their box)",
            "vis": {
                "0": "outside the image",
                "1": "occluded by another object",
                "2": "self-occluded",
                "3": "visible",
                "4": "unknown",
            },
            "bbox": "[x, y, w, h], w = x_max - x_min (bop_toolkit calc_2d_bbox); [-1,-1,-1,-1] when not visible",
        },
        "units": {
            "scene_gt": "mm",
            "scene_prior": "mm",
            "models": "mm",
            "scene_kp.z_m": "m",
            "keypoints": "m",
            "depth_png": f"depth_mm / {DEPTH_SCALE}",
            "scene_randomization": "m, rad",
        },
        "depth_scale": DEPTH_SCALE,
    }


def _camera(cfg: RandomizationConfig) -> dict:
    """camera.json: the intrinsics and image size of every frame."""
    return {
        "cx": cfg.cx,
        "cy": cfg.cy,
        "fx": cfg.fx,
        "fy": cfg.fy,
        "width": cfg.width,
        "height": cfg.height,
        "depth_scale": DEPTH_SCALE,
    }


def _scene_counts(n_total: int, done: set[int]) -> tuple[list[int], dict[int, int], dict[int, int]]:
    """The scenes of frames 0..n_total-1, the number of frames each should hold, and of those already done."""
    scenes_all = sorted({scene_and_image(i)[0] for i in range(n_total)})
    expected = {
        s: len(range(s * FRAMES_PER_SCENE, min(n_total, (s + 1) * FRAMES_PER_SCENE))) for s in scenes_all
    }
    count = {s: 0 for s in scenes_all}
    for i in done:
        s = scene_and_image(i)[0]
        if s in count:
            count[s] += 1
    return scenes_all, expected, count


def _progress_bar(progress: bool, n_total: int, n_done: int):
    """A tqdm bar on stderr (None without `progress`)."""
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(
        total=n_total,
        initial=n_done,
        unit="frame",
        desc="generate",
        file=sys.stderr,
        dynamic_ncols=True,
        smoothing=0.1,
    )


def _render_pending(
    job: Job,
    pending: list[int],
    workers: int,
    writer: DatasetWriter,
    expected: dict[int, int],
    count: dict[int, int],
    bar,
    rebuild_every_s: float,
) -> list[float]:
    """Render the pending frames (in this process for workers=1, else in a spawn pool), rebuilding a scene's
    JSON when it is complete, every rebuild_every_s and at the end. Returns each frame's finish time."""
    dirty: set[int] = set()
    last_rebuild = time.monotonic()
    times: list[float] = []

    def finished(i: int) -> None:
        nonlocal last_rebuild
        times.append(time.monotonic())
        s = scene_and_image(i)[0]
        count[s] += 1
        dirty.add(s)
        if bar is not None:
            bar.update(1)
        if count[s] == expected[s] or time.monotonic() - last_rebuild > rebuild_every_s:
            for d in sorted(dirty):
                writer.rebuild_scene(d)
            dirty.clear()
            last_rebuild = time.monotonic()

    try:
        if pending and workers == 1:
            _worker_init(job, overwrite_env=False)
            try:
                for i in pending:
                    finished(render_index(i))
            finally:
                _worker_close()
        elif pending:
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(workers, len(pending)), initializer=_worker_init, initargs=(job,)) as pool:
                for i in pool.imap_unordered(render_index, pending, chunksize=1):
                    finished(i)
    finally:
        for d in sorted(dirty):
            writer.rebuild_scene(d)
        if bar is not None:
            bar.close()
    return times


def _steady_rate(times: list[float], workers: int) -> float:
    """Frames/s after each worker's first frame (which pays its start-up)."""
    k = min(workers, len(times) - 1)
    return (
        (len(times) - 1 - k) / (times[-1] - times[k]) if len(times) - 1 > k and times[-1] > times[k] else 0.0
    )


def generate(
    mesh: str | Path,
    keypoints: str | Path,
    n: int,
    out: str | Path,
    *,
    seed: int = 0,
    workers: int = 1,
    config: RandomizationConfig | None = None,
    units: str = "auto",
    split: str = "train",
    obj_id: int = 1,
    antialias: bool = False,
    progress: bool = True,
    rebuild_every_s: float = 10.0,
    force_size: bool = False,
) -> dict:
    """Generate (or resume, or extend) a dataset of n frames in `out`. Returns a summary dict.

    `force_size`: accept a mesh whose diameter is outside the plausible range (the `--force` of the command)."""
    set_thread_env()
    if n < 1:
        raise GenerateError("n must be >= 1")
    if workers < 1:
        raise GenerateError("workers must be >= 1")
    out = Path(out)
    check_out_folder(out)
    lm, kp_json, kp_xyz = _load_inputs(mesh, keypoints, units, force_size)
    cfg = for_mesh(config or RandomizationConfig(), lm.mesh)
    identity = _dataset_identity(seed, cfg, lm, kp_json, split, obj_id, antialias)
    writer = DatasetWriter(out, split)
    n_total = _frame_count(out, identity, n)
    manifest = _manifest(mesh, lm, identity, n_total, seed, split, obj_id)
    writer.write_static({obj_id: lm}, {obj_id: kp_json}, manifest, _camera(cfg))
    _clear_temporaries(out / split)

    done = writer.finished_indices()
    pending = [i for i in range(n_total) if i not in done]
    scenes_all, expected, count = _scene_counts(n_total, done)
    job = Job(
        mesh_path=str(mesh),
        units=units,
        keypoints_xyz=kp_xyz.tolist(),
        config=cfg.to_json(),
        seed=int(seed),
        out=str(out),
        split=split,
        obj_id=obj_id,
        antialias=bool(antialias),
    )
    bar = _progress_bar(progress, n_total, n_total - len(pending))
    t0 = time.monotonic()
    times = _render_pending(job, pending, workers, writer, expected, count, bar, rebuild_every_s)
    # scenes finished in an earlier run keep their JSON; make sure every scene in range has it
    for s in scenes_all:
        if not (writer.scene_dir(s) / "scene_gt.json").exists():
            writer.rebuild_scene(s)
    elapsed = time.monotonic() - t0
    rendered = len(times)
    return {
        "steady_frames_per_s": _steady_rate(times, workers),
        "out": str(out),
        "n_frames": n_total,
        "rendered": rendered,
        "resumed_from": n_total - len(pending),
        "workers": workers,
        "seconds": elapsed,
        "frames_per_s": rendered / elapsed if elapsed > 0 and rendered else 0.0,
        "scenes": scenes_all,
    }


def config_from_file(path: str | Path | None, **overrides) -> RandomizationConfig:
    """A RandomizationConfig from a JSON file (any subset of its fields), then overrides (None = keep).

    When width/height are overridden and the file gives no intrinsics, the default camera is scaled to the new
    size (fx, fy by the size ratio; cx, cy by the pixel-centre rule c' = (c + 0.5) s - 0.5), so a smaller image
    sees the same view rather than a corner of it.
    """
    d = json.loads(Path(path).read_text()) if path else {}
    cfg = RandomizationConfig.from_json(d)
    ov = {k: v for k, v in overrides.items() if v is not None}
    if ("width" in ov or "height" in ov) and not ({"fx", "fy", "cx", "cy"} & set(d)):
        sx = ov.get("width", cfg.width) / cfg.width
        sy = ov.get("height", cfg.height) / cfg.height
        ov.update(fx=cfg.fx * sx, fy=cfg.fy * sy, cx=(cfg.cx + 0.5) * sx - 0.5, cy=(cfg.cy + 0.5) * sy - 0.5)
    return dataclasses.replace(cfg, **ov) if ov else cfg
