"""The two-stage estimator on onnxruntime, without torch: `keyloc predict --runtime onnx --model DIR`.

DIR is what `keyloc export` writes (nn_server/export.py; docs/formats.md "ONNX export"): localizer.onnx,
keypoints_prefix.onnx, keypoints_head.onnx and keyloc_onnx.json. This module re-implements in numpy (and cv2 for
the warps) the rules nn_server/two_stage.py applies around the networks, so that no nn_server module (which
imports torch) is needed:

- the localiser's resize (augment.resize_affine + augment.warp) and decode (nets.centernet.decode_centres);
- the crop rule (composite.crop_affine_for_box) and the inverse crop affine;
- the per-pass decoders (two_stage.decode_softmax: dark, local, softargmax) and the mixture covariance
  (uncertainty.covariance.softmax_mixture), times the calibration scale (global, or per score bin:
  uncertainty.calibration.binned_scale).

tests/test_onnx_export.py holds each copy to its original: the same crops byte for byte, and keypoints within
1e-3 px of TwoStage.predict's. MC dropout draws its masks with numpy (seeded by `seed`), not with torch's
generators: t > 1 gives other (equally distributed) samples than the torch path; t = 1 is the same computation.

OnnxPredictor is the service Predictor (clients/predictor.py) with its two service calls replaced by
onnxruntime and an in-process solve_pnp, so results have the same schema and the same PnP as the service path.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from clients.predictor import (
    COV_FLOOR_PX2,
    TWO_STAGE_MIN_SCORE,
    TWO_STAGE_PNP,
    TWO_STAGE_RANSAC_PX,
    KeypointSet,
    PnPSpec,
    PredictConfig,
    Predictor,
    _failed_pose,
    confidence_params,
    floor_covariances,
)

# nn_server/export.py writes these; kept here too because this module must not import nn_server (torch).
FORMAT = "keyloc.onnx"
VERSION = 1
MANIFEST = "keyloc_onnx.json"
FILES = {
    "localizer": "localizer.onnx",
    "keypoints_prefix": "keypoints_prefix.onnx",
    "keypoints_head": "keypoints_head.onnx",
}
DECODERS = ("dark", "local", "softargmax")
MAX_PASSES_PER_CALL = 32  # head passes per onnxruntime call: bounds the [t, C, h, w] mask's memory


class OnnxModelError(ValueError):
    """An export folder that cannot be used; the message names the file (and the field)."""


# ------------------------------------------------------------------------------------------------- geometry
# Copies of nn_server.augment / nn_server.composite (pixel-centre rule: integer coordinates are pixel centres).


def resize_affine(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """u' = (u + 0.5) * W'/W - 0.5 (and v): pixel edges onto pixel edges."""
    sy = dst_hw[0] / src_hw[0]
    sx = dst_hw[1] / src_hw[1]
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5]])


def crop_affine_for_box(box: np.ndarray, size: int, side_scale: float) -> np.ndarray:
    """A from image px to the square crop of side side_scale * (the box's larger pixel extent) about its centre."""
    box = np.asarray(box, np.float64)
    c = np.array([(box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0])
    side = float(side_scale * max(box[2] - box[0] + 1.0, box[3] - box[1] + 1.0, 2.0))
    k = size / side
    ox, oy = c[0] - side / 2, c[1] - side / 2
    return np.array([[k, 0.0, -ox * k - 0.5], [0.0, k, -oy * k - 0.5]])


def invert(A: np.ndarray) -> np.ndarray:
    return np.linalg.inv(np.vstack([A, [0.0, 0.0, 1.0]]))[:2]


def apply_affine(A: np.ndarray, uv: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    return uv @ A[:, :2].T + A[:, 2]


def warp(image: np.ndarray, A: np.ndarray, dst_hw: tuple[int, int]) -> np.ndarray:
    """Bilinear warp by A onto a dst_hw canvas (black outside the image); an axis that A shrinks by s < 1 is
    first blurred with a Gaussian of 0.6/s source px (augment.warp's anti-aliasing)."""
    sx, sy = np.linalg.norm(A[:, :2], axis=0)
    src = image
    if sx < 0.999 or sy < 0.999:
        sig_x = 0.6 / sx if sx < 0.999 else 0.0
        sig_y = 0.6 / sy if sy < 0.999 else 0.0
        src = cv2.GaussianBlur(image, (0, 0), sigmaX=max(sig_x, 1e-3), sigmaY=max(sig_y, 1e-3))
    h, w = dst_hw
    return cv2.warpAffine(
        src, A.astype(np.float64), (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0, 0, 0),
    )  # fmt: skip


def box_from_centre_size(u: float, v: float, w: float, h: float) -> np.ndarray:
    """The (x_min, y_min, x_max, y_max) pixel-centre box whose pixel extents are w, h."""
    return np.array([u - (w - 1) / 2.0, v - (h - 1) / 2.0, u + (w - 1) / 2.0, v + (h - 1) / 2.0])


def to_nchw(image: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] RGB -> float32 [1, 3, H, W] in [0, 1] (the networks' input)."""
    x = np.ascontiguousarray(np.asarray(image).transpose(2, 0, 1)[None], dtype=np.float32)
    return x / np.float32(255.0)


# ------------------------------------------------------------------------------------------------- decoding


def decode_centres(heat: np.ndarray, offset: np.ndarray, size: np.ndarray, k: int = 5) -> list[tuple]:
    """The top-k peaks of one image's localiser outputs ([C, h, w], [2, h, w], [2, h, w], float32) as
    (score, u, v, w, h, class) in localiser input px: sigmoid scores, 3x3 max-pool NMS, cell centre 4 x + 1.5
    plus offset, size exp(size)."""
    with np.errstate(over="ignore"):  # exp(-x) overflows to inf for x < -88: sigmoid 0, as torch gives
        s = (1.0 / (1.0 + np.exp(-heat.astype(np.float32)))).astype(np.float32)
    c, h, w = s.shape
    padded = np.pad(s, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    pooled = np.lib.stride_tricks.sliding_window_view(padded, (3, 3), axis=(1, 2)).max(axis=(-2, -1))
    peaks = np.where(pooled == s, s, np.float32(0.0)).reshape(-1)
    order = np.argsort(-peaks, kind="stable")[: min(k, peaks.size)]
    out = []
    for j in order:
        cls, rem = divmod(int(j), h * w)
        y, x = divmod(rem, w)
        bw, bh = np.exp(size[:, y, x].astype(np.float32))
        u = 4.0 * x + 1.5 + float(offset[0, y, x])
        v = 4.0 * y + 1.5 + float(offset[1, y, x])
        out.append((float(peaks[j]), u, v, float(bw), float(bh), cls))
    return out


def heatmap_to_image(xy: np.ndarray, stride: int) -> np.ndarray:
    """Cell coordinates (x, y) -> input px (s x + (s - 1)/2, s y + (s - 1)/2)."""
    return np.asarray(xy, dtype=np.float64) * stride + (stride - 1) / 2.0


def _dark_offsets(flat: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """nn_server.heatmaps' DARK step: Newton on log P about the argmax, clipped to +-1 cell."""
    n, h, w = flat.shape
    lg = np.log(np.maximum(np.pad(flat, ((0, 0), (1, 1), (1, 1)), mode="edge"), 1e-10))
    r = np.arange(n)
    cy, cx = my + 1, mx + 1

    def at(dy: int, dx: int) -> np.ndarray:
        return lg[r, cy + dy, cx + dx]

    c = at(0, 0)
    dx = 0.5 * (at(0, 1) - at(0, -1))
    dy = 0.5 * (at(1, 0) - at(-1, 0))
    dxx = at(0, 1) - 2 * c + at(0, -1)
    dyy = at(1, 0) - 2 * c + at(-1, 0)
    dxy = 0.25 * (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1))
    x_ok = (mx > 0) & (mx < w - 1)
    y_ok = (my > 0) & (my < h - 1)
    off = np.zeros((n, 2))
    det = dxx * dyy - dxy * dxy
    full = x_ok & y_ok & (dxx < 0) & (det > 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        ox = -(dyy * dx - dxy * dy) / det
        oy = -(dxx * dy - dxy * dx) / det
        off[full, 0] = ox[full]
        off[full, 1] = oy[full]
        ax = ~full & x_ok & (dxx < -1e-12)
        ay = ~full & y_ok & (dyy < -1e-12)
        off[ax, 0] = -dx[ax] / dxx[ax]
        off[ay, 1] = -dy[ay] / dyy[ay]
    return np.clip(np.nan_to_num(off), -1.0, 1.0)


def decode_softmax(logits: np.ndarray, stride: int, decoder: str) -> tuple[np.ndarray, np.ndarray]:
    """(uv [..., 2] crop px, score [...]) from logits [..., h, w] (two_stage.decode_softmax): the decoder's
    location of each spatial softmax, and its mass in the 3x3 cells about the argmax."""
    if decoder not in DECODERS:
        raise ValueError(f"decoder must be one of {DECODERS}, got {decoder!r}")
    z = np.asarray(logits, np.float64)
    lead, (h, w) = z.shape[:-2], z.shape[-2:]
    flat = z.reshape(-1, h, w)
    flat = flat - flat.max(axis=(1, 2), keepdims=True)
    p = np.exp(flat)
    p /= p.sum(axis=(1, 2), keepdims=True)
    n = flat.shape[0]
    idx = p.reshape(n, -1).argmax(axis=1)
    my, mx = np.divmod(idx, w)
    padded = np.pad(p, ((0, 0), (2, 2), (2, 2)))
    win5 = np.stack([padded[i, my[i] : my[i] + 5, mx[i] : mx[i] + 5] for i in range(n)])
    score = win5[:, 1:4, 1:4].sum(axis=(1, 2))
    if decoder == "dark":
        xy = np.stack([mx, my], axis=1).astype(np.float64) + _dark_offsets(p, mx, my)
    elif decoder == "local":
        oy, ox = np.mgrid[-2:3, -2:3]
        m = win5.sum(axis=(1, 2))
        xy = np.stack([mx + (win5 * ox).sum(axis=(1, 2)) / m, my + (win5 * oy).sum(axis=(1, 2)) / m], axis=1)
    else:
        xs, ys = np.arange(w), np.arange(h)
        xy = np.stack([(p.sum(axis=1) * xs).sum(axis=1), (p.sum(axis=2) * ys).sum(axis=1)], axis=1)
    return heatmap_to_image(xy, stride).reshape(*lead, 2), score.reshape(lead)


def softmax_mixture(logits: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """(mu [K, 2] cells, Sigma [K, 2, 2] crop px^2) of the mixture of the t spatial softmaxes of logits
    [t, K, h, w]: mean within-pass covariance + covariance of the pass means, times stride^2, + stride^2/12 I."""
    z = np.asarray(logits, np.float64)
    t, k, h, w = z.shape
    z = z.reshape(t, k, -1)
    z = z - z.max(axis=-1, keepdims=True)
    p = np.exp(z)
    p /= p.sum(axis=-1, keepdims=True)
    p = p.reshape(t, k, h, w)
    px = p.sum(axis=2)
    py = p.sum(axis=3)
    xs = np.arange(w, dtype=np.float64)
    ys = np.arange(h, dtype=np.float64)
    mx = px @ xs
    my = py @ ys
    exx = px @ (xs * xs) - mx * mx
    eyy = py @ (ys * ys) - my * my
    exy = np.einsum("tkhw,h,w->tk", p, ys, xs) - mx * my
    mu_i = np.stack([mx, my], axis=-1)
    mu = mu_i.mean(axis=0)
    within = np.stack([np.stack([exx, exy], -1), np.stack([exy, eyy], -1)], -2).mean(axis=0)
    d = mu_i - mu[None]
    between = np.einsum("tki,tkj->kij", d, d) / t
    cov = (within + between) * float(stride) ** 2 + np.eye(2)[None] * (float(stride) ** 2 / 12.0)
    return mu, cov


def dropout_masks(t: int, shape: tuple[int, ...], p: float, seed: int = 0) -> np.ndarray:
    """t MC-dropout masks [t, *shape] float32: keep / (1 - p) with keep ~ Bernoulli(1 - p); ones when p = 0."""
    if p <= 0.0:
        return np.ones((t, *shape), np.float32)
    rng = np.random.default_rng(int(seed))
    keep = rng.random((t, *shape), dtype=np.float32) >= np.float32(p)
    return keep.astype(np.float32) / np.float32(1.0 - p)


# ------------------------------------------------------------------------------------------------- model


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _field(man: dict, dotted: str, where: Path, kind: type | tuple = object):
    """man["a"]["b"] for "a.b"; OnnxModelError naming the file and the field when it is missing or mistyped."""
    cur: object = man
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise OnnxModelError(f"{where}: field {dotted} is missing")
        cur = cur[part]
    if not isinstance(cur, kind) or (isinstance(cur, bool) and kind in (int, float, (int, float))):
        raise OnnxModelError(f"{where}: field {dotted} has the wrong type ({type(cur).__name__})")
    return cur


def _threads() -> int:
    """onnxruntime's intra-op threads: KEYLOC_THREADS when set (co-located processes, see protocol/threads.py),
    else 0 (onnxruntime's default: one per core)."""
    n = os.environ.get("KEYLOC_THREADS")
    return max(1, int(n)) if n else 0


class OnnxTwoStage:
    """The three graphs of an export folder with the rules that join them (the numpy twin of TwoStage)."""

    def __init__(self, folder: Path, man: dict, sessions: dict) -> None:
        self.folder = folder
        self.manifest = man
        self.sessions = sessions
        where = folder / MANIFEST
        self.localizer_hw = tuple(int(v) for v in _field(man, "localizer.input_hw", where, list))
        self.min_score = float(_field(man, "localizer.min_score", where, (int, float)))
        self.crop_size = int(_field(man, "crop.size", where, int))
        self.side_scale = float(_field(man, "crop.side_scale", where, (int, float)))
        self.stride = int(_field(man, "keypoint_network.heatmap_stride", where, int))
        head_in = _field(man, "keypoint_network.head.inputs.mask", where, list)
        self.mask_shape = tuple(int(v) for v in head_in[1:])
        self.p = float(_field(man, "dropout.p", where, (int, float)))
        self.decoder = str(_field(man, "decoder.name", where, str))
        if self.decoder not in DECODERS:
            raise OnnxModelError(f"{where}: field decoder.name is {self.decoder!r}, not one of {DECODERS}")
        self.cov_scale = float(_field(man, "covariance.calibration_scale", where, (int, float)))
        self.cov_bins = _field(man, "covariance", where, dict).get("calibration_bins")
        if self.cov_bins is not None:
            edges = _field(man, "covariance.calibration_bins.edges", where, list)
            scales = _field(man, "covariance.calibration_bins.scales", where, list)
            if len(scales) != len(edges) + 1:
                raise OnnxModelError(
                    f"{where}: field covariance.calibration_bins has {len(scales)} scales for {len(edges)} edges "
                    "(want one more scale than edges)"
                )
            self.cov_bins = {"edges": np.asarray(edges, np.float64), "scales": np.asarray(scales, np.float64)}
        self.keypoint_names = list(_field(man, "keypoints.names", where, list))
        self.keypoints_sha256 = str(_field(man, "keypoints.sha256", where, str))
        self.keypoints_xyz = np.asarray(_field(man, "keypoints.xyz_m", where, list), np.float64).reshape(
            -1, 3
        )
        self.hull_m = np.asarray(_field(man, "geometry.hull_m", where, list), np.float64).reshape(-1, 3)
        self.step = int((man.get("source") or {}).get("keypoint_step") or 0)
        self.pose_confidence = man.get("pose_confidence")  # None: the export carries no fitted confidence
        if len(self.keypoints_xyz) != len(self.keypoint_names):
            raise OnnxModelError(
                f"{where}: field keypoints.xyz_m has {len(self.keypoints_xyz)} points for "
                f"{len(self.keypoint_names)} names"
            )

    @classmethod
    def load(cls, folder: str | Path, threads: int | None = None) -> OnnxTwoStage:
        """Read and check an export folder: the manifest's format and fields, each graph's sha256 and its
        inputs and outputs. OnnxModelError names the file (and field) of the first problem."""
        import onnxruntime as ort

        folder = Path(folder)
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
            raise OnnxModelError(
                f"{where}: field version is {man.get('version')!r}, this keyloc reads {VERSION}"
            )
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = _threads() if threads is None else int(threads)
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3  # onnxruntime's warnings go to stderr; keyloc reports problems itself
        sessions = {}
        for key, default in FILES.items():
            rel = _field(man, f"files.{key}.path", where, str)
            path = folder / rel
            if rel != default:
                raise OnnxModelError(f"{where}: field files.{key}.path is {rel!r}, want {default!r}")
            if not path.is_file():
                raise OnnxModelError(f"{path}: no such file (named by {where.name} files.{key})")
            want = _field(man, f"files.{key}.sha256", where, str)
            if _sha256(path) != want:
                raise OnnxModelError(
                    f"{path}: sha256 differs from {where.name} files.{key}.sha256 (changed or corrupt; export again)"
                )
            try:
                sessions[key] = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
            except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf/... classes
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise OnnxModelError(f"{path}: onnxruntime cannot load it: {first}") from None
        model = cls(folder, man, sessions)
        model._check_graphs()
        return model

    def _check_graphs(self) -> None:
        want = {
            "localizer": (("image",), ("heat", "offset", "size")),
            "keypoints_prefix": (("crop",), ("features",)),
            "keypoints_head": (("features", "mask"), ("logits",)),
        }
        for key, (ins, outs) in want.items():
            s = self.sessions[key]
            got_in = tuple(i.name for i in s.get_inputs())
            got_out = tuple(o.name for o in s.get_outputs())
            if got_in != ins or got_out != outs:
                raise OnnxModelError(
                    f"{self.folder / FILES[key]}: graph has inputs {list(got_in)} and outputs {list(got_out)}, "
                    f"want {list(ins)} -> {list(outs)} (files swapped?)"
                )
        shape = self.sessions["localizer"].get_inputs()[0].shape
        if [d for d in shape[2:]] != list(self.localizer_hw):
            raise OnnxModelError(
                f"{self.folder / FILES['localizer']}: input image is {shape}, but {MANIFEST} "
                f"localizer.input_hw is {list(self.localizer_hw)}"
            )
        shape = self.sessions["keypoints_prefix"].get_inputs()[0].shape
        if [d for d in shape[2:]] != [self.crop_size, self.crop_size]:
            raise OnnxModelError(
                f"{self.folder / FILES['keypoints_prefix']}: input crop is {shape}, but {MANIFEST} crop.size "
                f"is {self.crop_size}"
            )

    # --------------------------------------------------------------------------------------------- inference

    def localizer_affine(self, image_size: tuple[int, int]) -> np.ndarray:
        w, h = image_size
        return resize_affine((h, w), self.localizer_hw)

    def localize(self, image: np.ndarray, top_k: int = 5) -> list[dict]:
        """Detections in the image, best first: {"score", "box", "centre", "size"} (TwoStage.localize)."""
        h, w = image.shape[:2]
        A = self.localizer_affine((w, h))
        x = to_nchw(warp(image, A, self.localizer_hw))
        heat, offset, size = self.sessions["localizer"].run(None, {"image": x})
        dets = []
        for s, u, v, bw, bh, _cls in decode_centres(heat[0], offset[0], size[0], top_k):
            cu = (u - A[0, 2]) / A[0, 0]
            cv_ = (v - A[1, 2]) / A[1, 1]
            fw, fh = bw / A[0, 0], bh / A[1, 1]
            dets.append(
                {
                    "score": s,
                    "box": box_from_centre_size(cu, cv_, fw, fh),
                    "centre": [cu, cv_],
                    "size": [fw, fh],
                }
            )
        return dets

    def crop(self, image: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(crop uint8 [S, S, 3], A image px -> crop px) by the crop rule."""
        A = crop_affine_for_box(box, self.crop_size, self.side_scale)
        return warp(image, A, (self.crop_size, self.crop_size)), A

    def logits(self, crop: np.ndarray, t: int = 20, seed: int = 0) -> np.ndarray:
        """Head logits [t, K, h, w] of one crop: t = 1 is the deterministic pass (a mask of ones), else t
        passes with dropout_masks(t, ..., p, seed)."""
        if t < 1:
            raise ValueError(f"t must be >= 1, got {t}")
        (feats,) = self.sessions["keypoints_prefix"].run(None, {"crop": to_nchw(crop)})
        if t == 1:
            masks = np.ones((1, *self.mask_shape), np.float32)
        else:
            masks = dropout_masks(t, self.mask_shape, self.p, seed)
        head = self.sessions["keypoints_head"]
        parts = [
            head.run(None, {"features": feats, "mask": masks[i : i + MAX_PASSES_PER_CALL]})[0]
            for i in range(0, t, MAX_PASSES_PER_CALL)
        ]
        return np.concatenate(parts) if len(parts) > 1 else parts[0]

    def keypoints_in_crop(
        self, crop: np.ndarray, t: int = 20, seed: int = 0, decoder: str | None = None
    ) -> dict:
        """{"uv" [K, 2] crop px, "cov" [K, 2, 2] crop px^2 (uncalibrated), "score" [K], "logits"}."""
        logits = self.logits(crop, t, seed)
        uv_t, score_t = decode_softmax(logits, self.stride, decoder or self.decoder)
        _, cov = softmax_mixture(logits, self.stride)
        return {"uv": uv_t.mean(axis=0), "cov": cov, "score": score_t.mean(axis=0), "logits": logits}

    def predict(
        self,
        image: np.ndarray,
        box: np.ndarray | None = None,
        t: int = 20,
        seed: int = 0,
        decoder: str | None = None,
        calibrated: bool = True,
    ) -> dict:
        """TwoStage.predict: keypoints (image px) with covariances (image px^2) from the caller's box, else the
        localiser's best detection; found False when its score is below min_score."""
        t0 = time.perf_counter()
        loc_score = None
        source = "caller"
        if box is None:
            dets = self.localize(image, top_k=1)
            loc_score = dets[0]["score"] if dets else 0.0
            if not dets or loc_score < self.min_score:
                return {
                    "found": False,
                    "reason": f"the localiser's best score {loc_score:.3f} is below {self.min_score} "
                    "(object absent, or not recognisable)",
                    "box": None,
                    "box_source": "localizer",
                    "localizer_score": loc_score,
                    "timing_ms": {"localizer": 1e3 * (time.perf_counter() - t0)},
                }
            box = dets[0]["box"]
            source = "localizer"
        t1 = time.perf_counter()
        crop, A = self.crop(image, np.asarray(box, np.float64))
        r = self.keypoints_in_crop(crop, t, seed, decoder)
        Ainv = invert(A)
        uv = apply_affine(Ainv, r["uv"])
        D = Ainv[:, :2]
        cov = np.einsum("ij,kjl,ml->kim", D, r["cov"], D)
        scale = self.calibration_scale(r["score"]) if calibrated else 1.0
        t2 = time.perf_counter()
        return {
            "found": True,
            "reason": None,
            "box": [float(v) for v in box],
            "box_source": source,
            "localizer_score": loc_score,
            "uv": uv,
            "cov": cov * np.reshape(scale, (-1, 1, 1)),
            "cov_scale": scale,
            "score": r["score"],
            "timing_ms": {"localizer": 1e3 * (t1 - t0), "keypoints": 1e3 * (t2 - t1)},
        }

    def calibration_scale(self, score: np.ndarray) -> float | np.ndarray:
        """The covariance scale TwoStage.predict applies: per keypoint by its score's bin when the export has
        calibration_bins (uncertainty.calibration.binned_scale), else the global calibration_scale."""
        if self.cov_bins is not None:
            return self.cov_bins["scales"][np.digitize(np.asarray(score, np.float64), self.cov_bins["edges"])]
        return self.cov_scale if self.cov_scale else 1.0

    def info(self) -> dict:
        """The `load` reply's model info fields a Predictor reads (kind, geometry, keypoints)."""
        return {
            "kind": "two_stage",
            "name": "two_stage",
            "runtime": "onnx",
            "keypoint_names": self.keypoint_names,
            "keypoints_sha256": self.keypoints_sha256,
            "step": self.step,
            "geometry": dict(self.manifest.get("geometry") or {}),
        }


# ------------------------------------------------------------------------------------------------- predictor


class OnnxPredictor(Predictor):
    """image -> pose in this process: the service Predictor's flow (predict, estimate, the result schema) with
    the NN service's predict replaced by OnnxTwoStage and the scene service's solve_pnp by a local call.

    The base class's __init__ is not called: it connects to the two services and loads the model there."""

    def __init__(
        self, model_dir: str | Path, keypoints: KeypointSet, config: PredictConfig | None = None,
        threads: int | None = None, seed: int = 0,
    ) -> None:  # fmt: skip
        self.model = OnnxTwoStage.load(model_dir, threads)
        where = self.model.folder / MANIFEST
        if keypoints.sha256 and keypoints.sha256 != self.model.keypoints_sha256:
            src = keypoints.path or "the keypoint set"
            raise OnnxModelError(
                f"{where}: field keypoints.sha256 is {self.model.keypoints_sha256}, but {src} has "
                f"{keypoints.sha256}: the model was exported for another keypoint set"
            )
        if len(keypoints.names) != len(self.model.keypoint_names):
            raise OnnxModelError(
                f"{where}: field keypoints.names holds {len(self.model.keypoint_names)} keypoints, "
                f"{keypoints.path or 'the keypoint set'} {len(keypoints.names)}"
            )
        self.keypoints = keypoints
        self.config = config or PredictConfig()
        if self.config.refine:
            # Predictor.predict's refine pass computes its box with nn_server.two_stage (torch)
            raise ValueError("the onnx runtime does not run the refine pass (PredictConfig.refine)")
        self.model_path = str(self.model.folder.resolve())
        self.nn_args: dict = {}
        self.seed = int(seed)
        self.model_info = {"model": self.model.info()}
        self.two_stage = True
        self.hull = self.model.hull_m
        if self.config.pnp is None:
            self.config.pnp = PnPSpec.parse(TWO_STAGE_PNP, TWO_STAGE_RANSAC_PX)
        if self.config.min_score is None:
            self.config.min_score = TWO_STAGE_MIN_SCORE
        # the caller's parameters, else the export's fitted ones, else the unfitted χ² test (as the service's)
        try:
            self.confidence_params = confidence_params(self.config.confidence, self.model.pose_confidence)
        except ValueError as e:
            raise OnnxModelError(f"{where}: {e}") from None

    def close(self) -> None:
        self.model.sessions.clear()

    def nn_predict(
        self,
        image: np.ndarray,
        prior_uv: np.ndarray | None = None,
        prior_valid: np.ndarray | None = None,
        box: np.ndarray | None = None,
    ) -> dict:
        """The NN service's two-stage predict result (nn_server/ops_two_stage.handle_predict), computed here.
        Priors are not used (the two-stage estimator has no prior input)."""
        m = self.model
        t = int(self.config.mc) if self.config.mc is not None else 20
        if not 1 <= t <= 256:
            raise ValueError(f"mc (t) must lie in [1, 256], got {t}")
        decoder = self.nn_args.get("decoder") or m.decoder
        t0 = time.perf_counter()
        r = m.predict(np.ascontiguousarray(image), box, t=t, seed=self.seed, decoder=decoder)
        res: dict = {
            "found": r["found"],
            "reason": r["reason"],
            "box": r["box"],
            "box_source": r["box_source"],
            "localizer_score": r["localizer_score"],
            "model": {
                "name": "two_stage",
                "runtime": "onnx",
                "step": m.step,
                "keypoints_sha256": m.keypoints_sha256,
                "prior_used": False,
            },
            "keypoints": [],
        }
        if r["found"]:
            res["keypoints"] = [
                {
                    "name": m.keypoint_names[j],
                    "uv": r["uv"][j].tolist(),
                    "cov": r["cov"][j].tolist(),
                    "score": float(r["score"][j]),
                    "visible_pred": bool(r["score"][j] >= 0.1),
                }
                for j in range(len(r["uv"]))
            ]
            sc = np.asarray(r["cov_scale"], np.float64)
            res["covariance"] = {
                "method": "softmax",
                "calibrated": bool(np.any(sc != 1.0)),
                "scale": sc.tolist() if sc.ndim else float(sc),
                "t": t,
                "seed": self.seed,
                "units": "px^2, image frame",
            }
        res["timing_ms"] = {**r["timing_ms"], "total": 1e3 * (time.perf_counter() - t0)}
        return res

    def solve(
        self, uv: np.ndarray, cov: np.ndarray, K: np.ndarray, used: np.ndarray, spec: PnPSpec | None = None
    ) -> dict:
        """solve_pnp on the used keypoints, as the scene service runs it for Predictor.solve."""
        from keyloc.convert.pnp import PnPError, solve_pnp

        spec = spec or self.config.pnp
        cov_used = None
        floored = 0
        if np.all(np.isfinite(cov[used])):
            cov_used, floored = floor_covariances(cov[used])
        try:
            res = solve_pnp(
                self.keypoints.xyz[used], uv[used], np.asarray(K, np.float64), method=spec.method,
                ransac=spec.ransac, ransac_px=spec.ransac_px, refine=spec.refine, cov=cov_used,
            )  # fmt: skip
        except PnPError as e:
            if e.code != "not_enough_keypoints":
                raise ValueError(f"solve_pnp: {e.message}") from None
            return _failed_pose(str(spec), [e.message])
        pose = res.to_json()
        pose["inliers"] = [int(used[i]) for i in pose["inliers"]]
        if floored:
            pose.setdefault("notes", []).append(
                f"{floored} keypoint covariance(s) were not positive definite; eigenvalues floored at {COV_FLOOR_PX2:.4g} px²"
            )
        return pose
