"""The ONNX export folder of the two-stage estimator (`keyloc.onnx` v1): names and the manifest's reader.

nn_server/export.py writes the folder (`keyloc export`), clients/onnx_predict.py reads it (`keyloc predict
--runtime onnx`); both take the names from here. docs/formats.md "ONNX export" is the reference:

    localizer.onnx          image [b, 3, H, W] -> heat [b, 1, H/4, W/4], offset [b, 2, ..], size [b, 2, ..]
    keypoints_prefix.onnx   crop [b, 3, S, S]  -> features [b, C, h, w]
    keypoints_head.onnx     features [1, C, h, w], mask [t, C, h, w] -> logits [t, K, h, w]
    keyloc_onnx.json        the manifest: sizes, rules, calibration, keypoints, geometry, files' sha256

No onnxruntime and no torch here.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from keyloc.decode import DECODERS

FORMAT = "keyloc.onnx"
VERSION = 1
MANIFEST = "keyloc_onnx.json"
FILES = {
    "localizer": "localizer.onnx",
    "keypoints_prefix": "keypoints_prefix.onnx",
    "keypoints_head": "keypoints_head.onnx",
}
# each graph's (input names, output names)
GRAPHS = {
    "localizer": (("image",), ("heat", "offset", "size")),
    "keypoints_prefix": (("crop",), ("features",)),
    "keypoints_head": (("features", "mask"), ("logits",)),
}


def to_nchw(image: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] RGB -> float32 [1, 3, H, W] in [0, 1], x = pixel / 255 (the graphs' image and crop
    input: the manifest's "input")."""
    x = np.ascontiguousarray(np.asarray(image).transpose(2, 0, 1)[None], dtype=np.float32)
    return x / np.float32(255.0)


def dropout_masks(t: int, shape: tuple[int, ...], p: float, seed: int = 0) -> np.ndarray:
    """t MC-dropout masks [t, *shape] float32: keep / (1 - p) with keep ~ Bernoulli(1 - p); ones when p = 0
    (the head's "mask" input: "dropout.mask")."""
    if p <= 0.0:
        return np.ones((t, *shape), np.float32)
    rng = np.random.default_rng(int(seed))
    keep = rng.random((t, *shape), dtype=np.float32) >= np.float32(p)
    return keep.astype(np.float32) / np.float32(1.0 - p)


class OnnxModelError(ValueError):
    """An export folder that cannot be used; the message names the file (and the field)."""


def sha256(path: Path) -> str:
    """The hex sha256 of a file's bytes (the manifest's files.<key>.sha256)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def field(man: dict, dotted: str, where: Path, kind: type | tuple = object):
    """man["a"]["b"] for "a.b"; OnnxModelError naming the file and the field when it is missing or mistyped."""
    cur: object = man
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise OnnxModelError(f"{where}: field {dotted} is missing")
        cur = cur[part]
    if not isinstance(cur, kind) or (isinstance(cur, bool) and kind in (int, float, (int, float))):
        raise OnnxModelError(f"{where}: field {dotted} has the wrong type ({type(cur).__name__})")
    return cur


def read_manifest(folder: Path) -> dict:
    """The manifest of an export folder, its format and version checked; OnnxModelError names the problem."""
    if not folder.is_dir():
        hint = (
            " (a checkpoint? `keyloc export --model M --out DIR` makes the folder)"
            if folder.is_file()
            else ""
        )
        raise OnnxModelError(f"{folder}: not an ONNX export folder{hint}")
    where = folder / MANIFEST
    if not where.is_file():
        raise OnnxModelError(f"{where}: no such file (`keyloc export` writes it beside the .onnx files)")
    try:
        man = json.loads(where.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise OnnxModelError(f"{where}: not readable JSON ({e})") from None
    if not isinstance(man, dict) or man.get("format") != FORMAT:
        got = man.get("format") if isinstance(man, dict) else type(man).__name__
        raise OnnxModelError(f"{where}: field format is {got!r}, want {FORMAT!r}")
    if man.get("version") != VERSION:
        raise OnnxModelError(f"{where}: field version is {man.get('version')!r}, this keyloc reads {VERSION}")
    return man


def graph_file(folder: Path, man: dict, key: str) -> Path:
    """The path of graph `key` (a FILES key), checked against the manifest: its name and its sha256."""
    where = folder / MANIFEST
    rel = field(man, f"files.{key}.path", where, str)
    path = folder / rel
    if rel != FILES[key]:
        raise OnnxModelError(f"{where}: field files.{key}.path is {rel!r}, want {FILES[key]!r}")
    if not path.is_file():
        raise OnnxModelError(f"{path}: no such file (named by {where.name} files.{key})")
    want = field(man, f"files.{key}.sha256", where, str)
    if sha256(path) != want:
        raise OnnxModelError(
            f"{path}: sha256 differs from {where.name} files.{key}.sha256 (changed or corrupt; export again)"
        )
    return path


class ExportManifest:
    """The fields of an export's manifest that a runtime reads (clients/onnx_predict.py's OnnxTwoStage), each
    checked for presence and type: OnnxModelError names the file and the field."""

    def __init__(self, folder: Path, man: dict) -> None:
        self.folder = folder
        self.manifest = man
        where = folder / MANIFEST
        self.localizer_hw = tuple(int(v) for v in field(man, "localizer.input_hw", where, list))
        self.min_score = float(field(man, "localizer.min_score", where, (int, float)))
        self.crop_size = int(field(man, "crop.size", where, int))
        self.side_scale = float(field(man, "crop.side_scale", where, (int, float)))
        self.stride = int(field(man, "keypoint_network.heatmap_stride", where, int))
        head_in = field(man, "keypoint_network.head.inputs.mask", where, list)
        self.mask_shape = tuple(int(v) for v in head_in[1:])
        self.p = float(field(man, "dropout.p", where, (int, float)))
        self.decoder = str(field(man, "decoder.name", where, str))
        if self.decoder not in DECODERS:
            raise OnnxModelError(f"{where}: field decoder.name is {self.decoder!r}, not one of {DECODERS}")
        self.cov_scale = float(field(man, "covariance.calibration_scale", where, (int, float)))
        self.cov_bins = field(man, "covariance", where, dict).get("calibration_bins")
        if self.cov_bins is not None:
            edges = field(man, "covariance.calibration_bins.edges", where, list)
            scales = field(man, "covariance.calibration_bins.scales", where, list)
            if len(scales) != len(edges) + 1:
                raise OnnxModelError(
                    f"{where}: field covariance.calibration_bins has {len(scales)} scales for {len(edges)} edges "
                    "(want one more scale than edges)"
                )
            self.cov_bins = {"edges": np.asarray(edges, np.float64), "scales": np.asarray(scales, np.float64)}
        self.keypoint_names = list(field(man, "keypoints.names", where, list))
        self.keypoints_sha256 = str(field(man, "keypoints.sha256", where, str))
        self.keypoints_xyz = np.asarray(field(man, "keypoints.xyz_m", where, list), np.float64).reshape(-1, 3)
        self.hull_m = np.asarray(field(man, "geometry.hull_m", where, list), np.float64).reshape(-1, 3)
        self.step = int((man.get("source") or {}).get("keypoint_step") or 0)
        self.pose_confidence = man.get("pose_confidence")  # None: the export carries no fitted confidence
        if len(self.keypoints_xyz) != len(self.keypoint_names):
            raise OnnxModelError(
                f"{where}: field keypoints.xyz_m has {len(self.keypoints_xyz)} points for "
                f"{len(self.keypoint_names)} names"
            )

    def check_graphs(self, sessions: dict) -> None:
        """Each graph's input and output names (GRAPHS) and input sizes against the manifest's; sessions maps
        the FILES keys to onnxruntime sessions (anything with get_inputs / get_outputs)."""
        for key, (ins, outs) in GRAPHS.items():
            s = sessions[key]
            got_in = tuple(i.name for i in s.get_inputs())
            got_out = tuple(o.name for o in s.get_outputs())
            if got_in != ins or got_out != outs:
                raise OnnxModelError(
                    f"{self.folder / FILES[key]}: graph has inputs {list(got_in)} and outputs {list(got_out)}, "
                    f"want {list(ins)} -> {list(outs)} (files swapped?)"
                )
        shape = sessions["localizer"].get_inputs()[0].shape
        if [d for d in shape[2:]] != list(self.localizer_hw):
            raise OnnxModelError(
                f"{self.folder / FILES['localizer']}: input image is {shape}, but {MANIFEST} "
                f"localizer.input_hw is {list(self.localizer_hw)}"
            )
        shape = sessions["keypoints_prefix"].get_inputs()[0].shape
        if [d for d in shape[2:]] != [self.crop_size, self.crop_size]:
            raise OnnxModelError(
                f"{self.folder / FILES['keypoints_prefix']}: input crop is {shape}, but {MANIFEST} crop.size "
                f"is {self.crop_size}"
            )
