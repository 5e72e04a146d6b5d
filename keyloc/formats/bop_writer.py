"""Write keyloc datasets: the BOP layout plus keyloc's extension (docs/formats.md, "Datasets").

    DIR/manifest.json                       keyloc version, seed, conventions, units, randomization config
    DIR/camera.json                         BOP dataset camera (base intrinsics, image size, depth_scale)
    DIR/models/obj_%06d.ply (+ texture)     mm, in the INPUT mesh frame (not re-centred, unlike BOP)
    DIR/models/models_info.json             diameter, min/size in mm, and "keyloc_recentred": false
    DIR/keypoints/obj_%06d.json             the keypoint-set file (metres, mesh frame)
    DIR/<split>/<scene %06d>/rgb/%06d.png, depth/%06d.png (uint16 = depth_mm / 0.1),
        mask/%06d_%06d.png, mask_visib/%06d_%06d.png,
        scene_camera.json, scene_gt.json, scene_gt_info.json,
        scene_kp.json, scene_prior.json, scene_randomization.json
        keyloc_frames/%06d.json             one record per finished frame (see below)

Frame index i lives in scene i // 1000 as image i % 1000.

Completeness. Every file is written to a temporary name in its folder and moved into place with os.replace, so
no reader sees a partly written file. A frame's images are written first, then its record
`keyloc_frames/%06d.json` (which holds all its JSON entries). A frame is finished iff its record exists; the
scene-level JSON files are rebuilt from the records (atomically too), so they only ever list finished frames,
and a run killed at any point resumes by rendering the frames that have no record.
"""

from __future__ import annotations

import json
import os
import re
import secrets
from pathlib import Path

import cv2
import numpy as np

from keyloc.pixels import MM_PER_M

FRAMES_PER_SCENE = 1000
DEPTH_SCALE = 0.1  # depth PNG value = depth_mm / DEPTH_SCALE
RECORDS_DIR = "keyloc_frames"
SCENE_FILES = (
    "scene_camera.json",
    "scene_gt.json",
    "scene_gt_info.json",
    "scene_kp.json",
    "scene_prior.json",
    "scene_randomization.json",
)


def scene_and_image(index: int) -> tuple[int, int]:
    return index // FRAMES_PER_SCENE, index % FRAMES_PER_SCENE


# ---------------------------------------------------------------------------------------------------------
# atomic files


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see either the old file or the whole new one.

    The temporary file is created with mode 0o666 and the kernel applies the process umask, as for any new file
    (0o644 under umask 022); tempfile.mkstemp would make it 0o600, unreadable for other users and containers."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(6)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def dumps_json(obj) -> bytes:
    return (json.dumps(obj, indent=None, separators=(", ", ": ")) + "\n").encode()


def atomic_write_json(path: str | Path, obj) -> None:
    atomic_write_bytes(path, dumps_json(obj))


def encode_png(img: np.ndarray) -> bytes:
    """PNG bytes of a uint8 HxWx3 RGB, uint8 HxW or uint16 HxW image (deterministic for the same array)."""
    if img.ndim == 3:
        img = np.ascontiguousarray(img[:, :, ::-1])
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def depth_to_png16(depth_m: np.ndarray, depth_scale: float = DEPTH_SCALE) -> np.ndarray:
    """uint16 depth image: round(depth_mm / depth_scale); 0 where there is no surface or where the value does
    not fit 16 bits (beyond 6.5535 m at depth_scale 0.1)."""
    v = np.rint(depth_m.astype(np.float64) * MM_PER_M / depth_scale)
    v[(v > 65535) | ~np.isfinite(v) | (depth_m <= 0)] = 0
    return v.astype(np.uint16)


# ---------------------------------------------------------------------------------------------------------
# models


def _texture_image(mesh):
    """The PIL texture image of a trimesh mesh with UVs, or None."""
    vis = mesh.visual
    if getattr(vis, "kind", None) != "texture" or getattr(vis, "uv", None) is None:
        return None
    mat = getattr(vis, "material", None)
    img = getattr(mat, "image", None)
    if img is None:
        img = getattr(mat, "baseColorTexture", None)
    return img


def write_model_ply(path: str | Path, mesh, texture_name: str | None = None) -> list[Path]:
    """Write a trimesh mesh (metres) as a binary little-endian PLY in millimetres, in the same frame.

    Vertices carry x y z and nx ny nz; vertex colours become red green blue alpha; a textured mesh gets
    per-vertex texture_u texture_v (trimesh's convention, v up, which is also MeshLab's and BOP's), a
    `comment TextureFile <name>` header line, and the texture image written beside the PLY as <name>
    (PNG). trimesh's own PLY export writes neither the comment nor the image. Returns the written paths.
    """
    path = Path(path)
    v = np.asarray(mesh.vertices, dtype=np.float64) * MM_PER_M
    f = np.asarray(mesh.faces, dtype=np.int32)
    n = np.asarray(mesh.vertex_normals, dtype=np.float64)
    tex = _texture_image(mesh)
    colors = None
    if tex is None and getattr(mesh.visual, "kind", None) == "vertex":
        colors = np.asarray(mesh.visual.vertex_colors, dtype=np.uint8)
    written = []
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment written by keyloc (units: mm, input mesh frame)",
    ]
    if tex is not None:
        texture_name = texture_name or path.stem + ".png"
        header.append(f"comment TextureFile {texture_name}")
    header += [
        f"element vertex {len(v)}",
        "property float x",
        "property float y",
        "property float z",
        "property float nx",
        "property float ny",
        "property float nz",
    ]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        header += [
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            "property uchar alpha",
        ]
        fields += [("r", "u1"), ("g", "u1"), ("b", "u1"), ("a", "u1")]
    if tex is not None:
        header += ["property float texture_u", "property float texture_v"]
        fields += [("tu", "<f4"), ("tv", "<f4")]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    vert = np.zeros(len(v), dtype=np.dtype(fields))
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    vert["nx"], vert["ny"], vert["nz"] = n[:, 0], n[:, 1], n[:, 2]
    if colors is not None:
        c = (
            colors
            if colors.shape[1] == 4
            else np.concatenate([colors, np.full((len(v), 1), 255, np.uint8)], 1)
        )
        vert["r"], vert["g"], vert["b"], vert["a"] = c[:, 0], c[:, 1], c[:, 2], c[:, 3]
    if tex is not None:
        uv = np.asarray(mesh.visual.uv, dtype=np.float64)
        vert["tu"], vert["tv"] = uv[:, 0], uv[:, 1]
    face = np.zeros(len(f), dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    face["n"] = 3
    face["i"] = f
    data = ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()
    if tex is not None:
        import io

        buf = io.BytesIO()
        tex.convert("RGB" if tex.mode not in ("RGB", "RGBA") else tex.mode).save(buf, format="PNG")
        tex_path = path.parent / texture_name
        atomic_write_bytes(tex_path, buf.getvalue())
        written.append(tex_path)
    atomic_write_bytes(path, data)
    written.insert(0, path)
    return written


def models_info_entry(mesh, diameter_m: float) -> dict:
    """A models_info.json entry in mm. keyloc models keep the input frame, so min_* is not -size_*/2."""
    v = np.asarray(mesh.vertices, dtype=np.float64) * MM_PER_M
    lo, hi = v.min(axis=0), v.max(axis=0)
    return {
        "diameter": float(diameter_m * MM_PER_M),
        "min_x": float(lo[0]),
        "min_y": float(lo[1]),
        "min_z": float(lo[2]),
        "size_x": float(hi[0] - lo[0]),
        "size_y": float(hi[1] - lo[1]),
        "size_z": float(hi[2] - lo[2]),
        "keyloc_recentred": False,
        "keyloc_frame": "input mesh frame (not centred on the bounding box, unlike BOP models)",
    }


# ---------------------------------------------------------------------------------------------------------
# the dataset


def frame_record(frame_gt, params_json: dict, depth_scale: float = DEPTH_SCALE) -> dict:
    """The per-frame record: every JSON entry of the frame, in the scene files' formats (mm, BOP names)."""
    K = np.asarray(frame_gt.K, dtype=np.float64)
    gt, info, kp, prior = [], [], [], []
    for gt_id, inst in enumerate(frame_gt.instances):
        gt.append(
            {
                "cam_R_m2c": np.asarray(inst.R, dtype=np.float64).reshape(9).tolist(),
                "cam_t_m2c": (np.asarray(inst.t, dtype=np.float64) * MM_PER_M).tolist(),
                "obj_id": int(inst.obj_id),
            }
        )
        info.append(
            {
                "bbox_obj": [int(x) for x in inst.bbox_obj],
                "bbox_visib": [int(x) for x in inst.bbox_visib],
                "px_count_all": int(inst.px_count_all),
                "px_count_valid": int(inst.px_count_valid),
                "px_count_visib": int(inst.px_count_visib),
                "visib_fract": float(inst.visib_fract),
            }
        )
        kp.append(
            {
                "obj_id": int(inst.obj_id),
                "gt_id": gt_id,
                "uv": np.asarray(inst.uv, dtype=np.float64).tolist(),
                "z_m": np.asarray(inst.z_m, dtype=np.float64).tolist(),
                "vis": [int(x) for x in inst.vis],
            }
        )
        if inst.prior_R is not None:
            prior.append(
                {
                    "cam_R_m2c": np.asarray(inst.prior_R, dtype=np.float64).reshape(9).tolist(),
                    "cam_t_m2c": (np.asarray(inst.prior_t, dtype=np.float64) * MM_PER_M).tolist(),
                    "obj_id": int(inst.obj_id),
                }
            )
    return {
        "scene_camera": {"cam_K": K.reshape(9).tolist(), "depth_scale": depth_scale},
        "scene_gt": gt,
        "scene_gt_info": info,
        "scene_kp": kp,
        "scene_prior": prior,
        "scene_randomization": params_json,
    }


class DatasetWriter:
    """Writes frames of one split into DIR. Safe to use from several processes at once for distinct frames;
    only one process should call rebuild_scene for a scene at a time."""

    def __init__(self, root: str | Path, split: str = "train", depth_scale: float = DEPTH_SCALE) -> None:
        self.root = Path(root)
        self.split = split
        self.depth_scale = depth_scale

    def scene_dir(self, scene_id: int) -> Path:
        return self.root / self.split / f"{scene_id:06d}"

    def record_path(self, index: int) -> Path:
        s, i = scene_and_image(index)
        return self.scene_dir(s) / RECORDS_DIR / f"{i:06d}.json"

    # -- static part

    def write_static(
        self,
        models: dict[int, object],
        keypoint_files: dict[int, dict],
        manifest: dict,
        camera: dict,
    ) -> None:
        """Manifest, models (LoadedMesh per obj_id), keypoint-set files (their JSON) and camera.json.

        The manifest comes first: a run killed while writing the rest leaves a folder that says whose it is, so
        the same command resumes there (generate refuses a non-empty folder without a manifest)."""
        atomic_write_bytes(self.root / "manifest.json", (json.dumps(manifest, indent=1) + "\n").encode())
        info = {}
        for obj_id, lm in sorted(models.items()):
            write_model_ply(self.root / "models" / f"obj_{obj_id:06d}.ply", lm.mesh)
            info[str(obj_id)] = models_info_entry(lm.mesh, lm.diameter)
        atomic_write_json(self.root / "models" / "models_info.json", info)
        for obj_id, kp in sorted(keypoint_files.items()):
            atomic_write_bytes(
                self.root / "keypoints" / f"obj_{obj_id:06d}.json", (json.dumps(kp, indent=1) + "\n").encode()
            )
        atomic_write_json(self.root / "camera.json", camera)

    # -- frames

    def write_frame(self, index: int, frame_gt, params_json: dict) -> None:
        """Images first (each atomic), then the record that marks the frame finished."""
        s, i = scene_and_image(index)
        d = self.scene_dir(s)
        atomic_write_bytes(d / "rgb" / f"{i:06d}.png", encode_png(frame_gt.rgb))
        atomic_write_bytes(
            d / "depth" / f"{i:06d}.png", encode_png(depth_to_png16(frame_gt.depth, self.depth_scale))
        )
        for gt_id, inst in enumerate(frame_gt.instances):
            atomic_write_bytes(
                d / "mask" / f"{i:06d}_{gt_id:06d}.png", encode_png(inst.mask.astype(np.uint8) * 255)
            )
            atomic_write_bytes(
                d / "mask_visib" / f"{i:06d}_{gt_id:06d}.png",
                encode_png(inst.mask_visib.astype(np.uint8) * 255),
            )
        atomic_write_json(self.record_path(index), frame_record(frame_gt, params_json, self.depth_scale))

    def finished_indices(self) -> set[int]:
        """Frame indices whose record exists."""
        done: set[int] = set()
        split_dir = self.root / self.split
        if not split_dir.is_dir():
            return done
        pat = re.compile(r"^(\d{6})\.json$")
        for scene in split_dir.iterdir():
            if not (scene.is_dir() and scene.name.isdigit()):
                continue
            rec_dir = scene / RECORDS_DIR
            if not rec_dir.is_dir():
                continue
            base = int(scene.name) * FRAMES_PER_SCENE
            for name in os.listdir(rec_dir):
                m = pat.match(name)
                if m:
                    done.add(base + int(m.group(1)))
        return done

    def rebuild_scene(self, scene_id: int) -> int:
        """Rebuild the scene JSON files from the finished frames' records. Returns the number of frames."""
        d = self.scene_dir(scene_id)
        rec_dir = d / RECORDS_DIR
        out: dict[str, dict] = {name[: -len(".json")]: {} for name in SCENE_FILES}
        names = (
            sorted(n for n in os.listdir(rec_dir) if re.match(r"^\d{6}\.json$", n))
            if rec_dir.is_dir()
            else []
        )
        for name in names:
            im_id = str(int(name[:6]))
            rec = json.loads((rec_dir / name).read_text())
            for key in out:
                out[key][im_id] = rec[key]
        for key, value in out.items():
            atomic_write_json(d / f"{key}.json", value)
        return len(names)
