"""Read keyloc datasets and real BOP datasets (LM-O-style test scenes) into metres.

A dataset root holds `<split>/<scene %06d>/scene_gt.json` etc. (and, for keyloc datasets, manifest.json,
keypoints/ and per-scene scene_kp.json / scene_prior.json / scene_randomization.json; see bop_writer).
Only the frames listed in scene_gt.json are read, and bop_writer lists only finished frames there, so a
half-written frame is never read as valid.

Real data may have no depth and no masks (the LM-O subset in shared/data has neither). Keypoint visibility then
comes from `render_visibility`: the annotated objects are rendered at their GT poses, and a keypoint is
0 outside the image, 1 occluded by another annotated object, 2 self-occluded, and otherwise 4 "unknown", never
3: an unannotated object (LM-O's benchvise) may hide it, and without a depth image nothing shows that it does not.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from keyloc.pixels import MM_PER_M, Vis


class DatasetError(ValueError):
    """A dataset folder that is missing, or whose files are malformed."""


@dataclass
class Instance:
    obj_id: int
    gt_id: int
    R: np.ndarray  # (3, 3) T_cam_model
    t: np.ndarray  # (3,) metres
    bbox_obj: list[int] | None = None  # BOP [x, y, w, h], [-1]*4 when empty
    bbox_visib: list[int] | None = None
    px_count_all: int | None = None
    px_count_valid: int | None = None
    px_count_visib: int | None = None
    visib_fract: float | None = None
    uv: np.ndarray | None = None  # (K, 2) from scene_kp.json
    z_m: np.ndarray | None = None
    vis: np.ndarray | None = None  # int codes, see module docstring
    prior_R: np.ndarray | None = None
    prior_t: np.ndarray | None = None


@dataclass
class Frame:
    split: str
    scene_id: int
    im_id: int
    K: np.ndarray
    depth_scale: float
    rgb_path: Path
    depth_path: Path | None
    instances: list[Instance] = field(default_factory=list)
    randomization: dict | None = None

    @property
    def key(self) -> tuple[int, int]:
        return self.scene_id, self.im_id


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None


def _first_existing(d: Path, stem: str, folders: tuple[str, ...], exts: tuple[str, ...]) -> Path | None:
    for folder in folders:
        for ext in exts:
            p = d / folder / f"{stem}{ext}"
            if p.exists():
                return p
    return None


class Dataset:
    """One split of a BOP/keyloc dataset. `frames()` lists (scene_id, im_id); `frame(s, i)` reads one."""

    def __init__(self, root: str | Path, split: str | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{root}: no such dataset folder")
        self.manifest = (
            _read_json(self.root / "manifest.json") if (self.root / "manifest.json").exists() else None
        )
        self.is_keyloc = self.manifest is not None
        if split is None:
            split = self.manifest.get("split") if self.manifest else None
        if split is None:
            candidates = sorted(
                p.name
                for p in self.root.iterdir()
                if p.is_dir() and any(c.name.isdigit() for c in p.iterdir())
            )
            if len(candidates) != 1:
                raise DatasetError(f"{root}: say which split to read (found {candidates or 'none'})")
            split = candidates[0]
        self.split = split
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise DatasetError(f"{self.split_dir}: no such split folder")
        self.models_dir = self.root / "models"
        info_path = self.models_dir / "models_info.json"
        self.models_info = _read_json(info_path) if info_path.exists() else {}
        self._scene_cache: dict[int, dict] = {}
        self._frames: list[tuple[int, int]] | None = None

    # -- listing

    def scene_ids(self) -> list[int]:
        return sorted(
            int(p.name)
            for p in self.split_dir.iterdir()
            if p.is_dir() and p.name.isdigit() and (p / "scene_gt.json").exists()
        )

    def _scene(self, scene_id: int) -> dict:
        if scene_id not in self._scene_cache:
            d = self.split_dir / f"{scene_id:06d}"
            s = {
                "dir": d,
                "gt": _read_json(d / "scene_gt.json"),
                "camera": _read_json(d / "scene_camera.json"),
            }
            for key, name in (
                ("info", "scene_gt_info.json"),
                ("kp", "scene_kp.json"),
                ("prior", "scene_prior.json"),
                ("rand", "scene_randomization.json"),
            ):
                p = d / name
                s[key] = _read_json(p) if p.exists() else None
            self._scene_cache[scene_id] = s
        return self._scene_cache[scene_id]

    def frames(self) -> list[tuple[int, int]]:
        if self._frames is None:
            out = []
            for s in self.scene_ids():
                out += [(s, int(k)) for k in self._scene(s)["gt"]]
            self._frames = sorted(out)
        return list(self._frames)

    def __len__(self) -> int:
        return len(self.frames())

    def __iter__(self):
        for s, i in self.frames():
            yield self.frame(s, i)

    # -- one frame

    def frame(self, scene_id: int, im_id: int) -> Frame:
        s = self._scene(scene_id)
        key = str(im_id)
        if key not in s["gt"]:
            raise DatasetError(f"scene {scene_id} has no finished image {im_id}")
        cam = s["camera"].get(key)
        if cam is None:
            raise DatasetError(f"scene {scene_id}: scene_camera.json lacks image {im_id}")
        K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
        stem = f"{im_id:06d}"
        rgb = _first_existing(s["dir"], stem, ("rgb", "gray"), (".png", ".jpg", ".tif"))
        if rgb is None:
            raise DatasetError(f"scene {scene_id}: no rgb image for {im_id}")
        depth = _first_existing(s["dir"], stem, ("depth",), (".png", ".tif"))
        insts = []
        for gt_id, g in enumerate(s["gt"][key]):
            inst = Instance(
                obj_id=int(g["obj_id"]),
                gt_id=gt_id,
                R=np.asarray(g["cam_R_m2c"], dtype=np.float64).reshape(3, 3),
                t=np.asarray(g["cam_t_m2c"], dtype=np.float64).reshape(3) / MM_PER_M,
            )
            if s["info"] is not None and key in s["info"]:
                gi = s["info"][key][gt_id]
                inst.bbox_obj = [int(x) for x in gi["bbox_obj"]]
                inst.bbox_visib = [int(x) for x in gi["bbox_visib"]]
                inst.px_count_all = int(gi["px_count_all"])
                inst.px_count_valid = int(gi["px_count_valid"])
                inst.px_count_visib = int(gi["px_count_visib"])
                inst.visib_fract = float(gi["visib_fract"])
            insts.append(inst)
        if s["kp"] is not None and key in s["kp"]:
            for e in s["kp"][key]:
                inst = insts[int(e["gt_id"])]
                inst.uv = np.asarray(e["uv"], dtype=np.float64).reshape(-1, 2)
                inst.z_m = np.asarray(e["z_m"], dtype=np.float64)
                inst.vis = np.asarray(e["vis"], dtype=np.int64)
        if s["prior"] is not None and key in s["prior"]:
            # priors are listed per annotated instance, in gt order
            for inst, p in zip(insts, s["prior"][key]):
                inst.prior_R = np.asarray(p["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
                inst.prior_t = np.asarray(p["cam_t_m2c"], dtype=np.float64).reshape(3) / MM_PER_M
        rand = s["rand"].get(key) if s["rand"] is not None else None
        return Frame(
            self.split, scene_id, im_id, K, float(cam.get("depth_scale", 1.0)), rgb, depth, insts, rand
        )

    def load_rgb(self, frame: Frame) -> np.ndarray:
        im = cv2.imread(str(frame.rgb_path), cv2.IMREAD_COLOR)
        if im is None:
            raise DatasetError(f"{frame.rgb_path}: unreadable image")
        return np.ascontiguousarray(im[:, :, ::-1])

    def load_depth(self, frame: Frame) -> np.ndarray | None:
        """float32 metres (0 = no measurement), or None when the dataset has no depth."""
        if frame.depth_path is None:
            return None
        d = cv2.imread(str(frame.depth_path), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise DatasetError(f"{frame.depth_path}: unreadable depth image")
        return (d.astype(np.float64) * frame.depth_scale / MM_PER_M).astype(np.float32)

    def load_mask(self, frame: Frame, gt_id: int, visible: bool = False) -> np.ndarray | None:
        """bool HxW mask (full or visible part) of instance gt_id, or None when the dataset has no masks."""
        folder = "mask_visib" if visible else "mask"
        p = self.split_dir / f"{frame.scene_id:06d}" / folder / f"{frame.im_id:06d}_{gt_id:06d}.png"
        if not p.exists():
            return None
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise DatasetError(f"{p}: unreadable mask")
        return m > 127

    # -- models and keypoints

    def model_path(self, obj_id: int) -> Path:
        return self.models_dir / f"obj_{obj_id:06d}.ply"

    def keypoints_path(self, obj_id: int) -> Path | None:
        p = self.root / "keypoints" / f"obj_{obj_id:06d}.json"
        return p if p.exists() else None

    def keypoints_xyz(self, obj_id: int) -> np.ndarray | None:
        """(K, 3) metres, model frame, from keypoints/obj_%06d.json; None when absent."""
        p = self.keypoints_path(obj_id)
        if p is None:
            return None
        d = _read_json(p)
        return np.asarray([k["xyz"] for k in d["keypoints"]], dtype=np.float64).reshape(-1, 3)

    def obj_ids(self) -> list[int]:
        return sorted(int(k) for k in self.models_info)


def load_semantic_keypoints(path: str | Path, dataset: str = "lmo") -> dict[int, np.ndarray]:
    """shared/data's kpts3d_semantic_keypoints.json ({dataset: {obj_id: [[x, y, z] mm]}}) in metres."""
    d = _read_json(Path(path))
    if dataset not in d:
        raise DatasetError(f"{path}: no {dataset!r} entry")
    return {int(k): np.asarray(v, dtype=np.float64).reshape(-1, 3) / MM_PER_M for k, v in d[dataset].items()}


def bbox_of_points(uv: np.ndarray) -> list[float]:
    """[x, y, w, h] of a point set, with w = max - min as in bop_toolkit's calc_2d_bbox."""
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return [float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1])]


def render_visibility(
    frame: Frame,
    meshes: dict[int, object],
    keypoints: dict[int, np.ndarray],
    renderer,
) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Keypoint (uv, z, vis) per gt_id for a real frame without depth, from renders of the annotated objects.

    `meshes` maps obj_id to a trimesh in metres (the dataset's models), `keypoints` obj_id to (K, 3) metres in
    the model frame; instances whose obj_id lacks either are rendered if they have a mesh (they still
    occlude) and get no entry. Codes: 0 outside, 1 occluded by another annotated object, 2 self-occluded,
    4 unknown (where a render would say 3: an unannotated object may still hide the point).
    """
    from keyloc.control.groundtruth import keypoint_ground_truth
    from keyloc.render.renderer import SceneObject

    insts = [i for i in frame.instances if i.obj_id in meshes]
    objects = [SceneObject(mesh=meshes[i.obj_id], R=i.R, t=i.t, obj_id=i.obj_id) for i in insts]
    if not objects:
        return {}
    res = renderer.render(objects, frame.K, rgb=False)
    out = {}
    for k, inst in enumerate(insts):
        if inst.obj_id not in keypoints:
            continue
        uv, z, vis = keypoint_ground_truth(
            keypoints[inst.obj_id], inst.R, inst.t, frame.K, objects, res.instance, k
        )
        vis = np.where(vis == Vis.VISIBLE, Vis.UNKNOWN, vis)
        out[inst.gt_id] = (uv, z, vis)
    return out
