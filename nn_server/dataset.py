"""Training samples from a keyloc or BOP dataset folder (layout in docs/formats.md), for offline training.

Reading goes through the Control flow's reader (keyloc.formats.bop_reader.Dataset), which converts BOP's mm
to metres at the boundary. Per annotated instance of the chosen object:
- keypoints: scene_kp.json's uv/vis when present (keyloc datasets); otherwise the keypoint set
  (DIR/keypoints/obj_%06d.json, or a given file) projected with the GT pose, vis 4 "unknown" (0 outside the image);
- a keypoint set given explicitly must be the dataset's own: its sha256 must be its canonical hash, and equal the
  hash of DIR/keypoints/obj_%06d.json and of manifest.json's identity where the dataset has them, and it must have
  as many keypoints as scene_kp.json (otherwise the checkpoint would carry one set's hash while the network learnt
  another set's keypoints);
- box: bbox_visib (else bbox_obj) of scene_gt_info.json ([x, y, w, h] with w = x_max - x_min, as in bop_toolkit),
  as (x0, y0, x1, y1), for crop mode;
- prior: scene_prior.json's pose, projected to prior_uv (prior_valid where in front of the camera).
In "full" input mode only one instance per image is used (a heatmap cannot tell two instances apart).
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from keyloc.keypoints import ModelKeypoints
from keyloc.pixels import Vis, on_image
from nn_server.trainer import Sample

if TYPE_CHECKING:
    from keyloc.formats.bop_reader import Dataset


@dataclass
class SampleRef:
    rgb_path: Path
    uv: np.ndarray
    vis: np.ndarray
    box: np.ndarray | None
    prior_uv: np.ndarray | None
    prior_valid: np.ndarray | None
    frame_id: str


def read_keypoint_set(path: str | Path) -> ModelKeypoints:
    """names, xyz and sha256 of a keyloc.keypoints file; ValueError (one line) when it cannot be read."""
    try:
        d = json.loads(Path(path).read_text())
    except OSError as e:
        raise ValueError(f"{path}: cannot read the keypoint set ({e.strerror})") from None
    except ValueError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    if not isinstance(d, dict) or d.get("format") != "keyloc.keypoints":
        raise ValueError(f"{path}: not a keyloc.keypoints file")
    try:
        kps = d["keypoints"]
        names = [str(k["name"]) for k in kps]
        xyz = np.asarray([k["xyz"] for k in kps], dtype=np.float64).reshape(len(kps), 3)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: malformed keypoints list ({type(e).__name__}: {e})") from None
    return ModelKeypoints(names, xyz, str(d.get("sha256", "")))


class KeypointSetMismatch(ValueError):
    """A keypoint-set file that is not the set the dataset was made with (or whose sha256 is wrong)."""


def check_keypoint_set(
    kset: ModelKeypoints, path: str | Path, ds: Dataset, obj_id: int, n_uv: int | None
) -> None:
    """Refuse a given keypoint set that the dataset `ds` was not made with.

    `n_uv`: the number of keypoints in the dataset's scene_kp.json (None when it has none)."""
    from keyloc.keypoints import canonical_sha256

    actual = canonical_sha256(kset.names, kset.xyz)
    if kset.sha256 != actual:
        raise KeypointSetMismatch(
            f"--keypoints {path}: its sha256 {kset.sha256[:16]}... is not the hash of its keypoints "
            f"({actual[:16]}...): the file was edited or damaged"
        )
    references = []
    own = ds.keypoints_path(obj_id)
    if own is not None:
        references.append((read_keypoint_set(own).sha256, str(own)))
    manifest = ds.manifest or {}
    objects = manifest.get("objects") or {}
    identity_sha = (manifest.get("identity") or {}).get("keypoints_sha256")
    if identity_sha and list(objects) == [str(obj_id)]:
        references.append((identity_sha, f"{ds.root / 'manifest.json'} identity"))
    for sha, where in references:
        if sha != kset.sha256:
            raise KeypointSetMismatch(
                f"--keypoints {path} is keypoint set {kset.sha256[:16]}..., but the dataset was made with set "
                f"{sha[:16]}... ({where}); pass that file, or leave --keypoints out"
            )
    if n_uv is not None and n_uv != len(kset.names):
        raise KeypointSetMismatch(
            f"--keypoints {path} has {len(kset.names)} keypoints, but the dataset's scene_kp.json has {n_uv}"
        )


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection uv = K (R X + t) / z; returns (uv [N, 2], z [N])."""
    xc = X @ R.T + t
    z = xc[:, 2]
    p = xc @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p[:, :2] / p[:, 2:3]
    return uv, z


def _box(b: list | None) -> np.ndarray | None:
    if b is None or b[2] <= 0 or b[3] <= 0:
        return None
    # bop_toolkit's calc_2d_bbox: [x_min, y_min, x_max - x_min, y_max - y_min]
    x, y, w, h = (float(v) for v in b)
    return np.array([x, y, x + w, y + h])


def index_dataset(
    root: str | Path,
    split: str | None = None,
    obj_id: int | None = None,
    keypoints: str | Path | None = None,
    one_per_image: bool = True,
) -> tuple[list[SampleRef], ModelKeypoints | None, int]:
    """(sample refs, keypoint set or None, obj_id) for every annotated instance of one object."""
    from keyloc.formats.bop_reader import Dataset

    ds = Dataset(root, split)
    frames = [ds.frame(s, i) for s, i in ds.frames()]
    ids = sorted({inst.obj_id for f in frames for inst in f.instances})
    if obj_id is None:
        if len(ids) != 1:
            raise ValueError(f"{root}: the dataset holds objects {ids}; choose one with --obj-id")
        obj_id = ids[0]
    if obj_id not in ids:
        raise ValueError(f"{root}: object {obj_id} is not annotated (objects {ids})")
    kpath = Path(keypoints) if keypoints else ds.keypoints_path(obj_id)
    kset = read_keypoint_set(kpath) if kpath else None
    if keypoints and kset is not None:
        n_uv = next(
            (len(i.uv) for f in frames for i in f.instances if i.obj_id == obj_id and i.uv is not None), None
        )
        check_keypoint_set(kset, kpath, ds, obj_id, n_uv)
    refs: list[SampleRef] = []
    for f in frames:
        for inst in f.instances:
            if inst.obj_id != obj_id:
                continue
            if inst.uv is not None:
                uv, vis = inst.uv, inst.vis
            elif kset is not None:
                uv, z = project(f.K, inst.R, inst.t, kset.xyz)
                vis = np.where(z > 0, Vis.UNKNOWN, Vis.OUTSIDE)
            else:
                raise ValueError(f"{root}: no scene_kp.json and no keypoint set for object {obj_id}")
            prior_uv = prior_valid = None
            if inst.prior_R is not None and kset is not None:
                prior_uv, pz = project(f.K, inst.prior_R, inst.prior_t, kset.xyz)
                prior_valid = pz > 0
                prior_uv = np.where(prior_valid[:, None], prior_uv, 0.0)
            box = _box(inst.bbox_visib) if inst.bbox_visib is not None else None
            if box is None and inst.bbox_obj is not None:
                box = _box(inst.bbox_obj)
            refs.append(
                SampleRef(
                    f.rgb_path,
                    np.asarray(uv, np.float64),
                    np.asarray(vis, np.int64),
                    box,
                    prior_uv,
                    prior_valid,
                    f"{f.split}/{f.scene_id}/{f.im_id}/{inst.gt_id}",
                )
            )
            if one_per_image:
                break
    if not refs:
        raise ValueError(f"{root}: no annotated instances of object {obj_id}")
    return refs, kset, obj_id


class DatasetSamples(Sequence):
    """Samples read lazily from their refs, with an LRU cache of decoded images."""

    def __init__(self, refs: list[SampleRef], cache: int = 512) -> None:
        self.refs = refs
        self.cache_size = cache
        self._cache: OrderedDict[int, Sample] = OrderedDict()

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, i: int) -> Sample:  # type: ignore[override]
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        import cv2

        r = self.refs[i]
        im = cv2.imread(str(r.rgb_path), cv2.IMREAD_COLOR)
        if im is None:
            raise ValueError(f"{r.rgb_path}: unreadable image")
        img = np.ascontiguousarray(im[:, :, ::-1])
        h, w = img.shape[:2]
        vis = r.vis.copy()
        outside = ~np.all(np.isfinite(r.uv), axis=1)
        uvf = np.nan_to_num(r.uv)
        outside |= ~on_image(uvf, w, h)
        vis[outside] = Vis.OUTSIDE
        s = Sample(img, uvf, vis, r.prior_uv, r.prior_valid, r.box, r.frame_id)
        self._cache[i] = s
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return s
