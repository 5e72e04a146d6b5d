"""ONNX export of the two-stage estimator (nn_server/two_stage/model.py) for runtimes without torch.

Three graphs and one manifest go into the export folder (docs/formats.md "ONNX export" is the reference):

    localizer.onnx          image [b, 3, H, W] -> heat [b, 1, H/4, W/4], offset [b, 2, ..], size [b, 2, ..]
    keypoints_prefix.onnx   crop [b, 3, S, S]  -> features [b, C, h, w]      (CropNet.forward_prefix)
    keypoints_head.onnx     features [1, C, h, w], mask [t, C, h, w] -> logits [t, K, h, w]
    keyloc_onnx.json        sizes, normalisation, crop rule, decode rules, dropout, calibration, keypoints, geometry

MC dropout is the head's only stochastic layer (nn_server/nets/cropnet.py), so the head graph takes the dropout
mask as an input and computes head(features * mask): the caller draws its own masks (keep ~ Bernoulli(1 - p),
mask = keep / (1 - p), the inverted dropout of nets.common.MCDropout) and runs t passes in one call, or passes a
mask of ones for the deterministic pass. No random number generator lives in a graph, so a runtime in any
language reproduces torch exactly given the same masks.

The graphs are exported from fp32 CPU copies of the networks in eval mode (batch-norm frozen, contiguous NCHW:
channels_last is a torch memory layout and does not exist in ONNX), with torch's TorchScript-based exporter
(the newer torch.export-based one needs onnxscript, which keyloc does not depend on). Every export is checked
before it is reported: onnxruntime runs each graph on a random input and must agree with fp32 torch to 1e-4.
"""

from __future__ import annotations

import copy
import json
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from keyloc.decode import DECODERS, LOCALIZER_CELL_CENTRE, LOCALIZER_STRIDE
from keyloc.formats.onnx import FILES, FORMAT, GRAPHS, MANIFEST, VERSION, sha256
from nn_server.two_stage.model import TwoStage

# The folder's names (FORMAT, VERSION, MANIFEST, FILES, GRAPHS) are keyloc/formats/onnx.py's, which the
# torch-free reader (clients/onnx_predict.py) imports too.
DEFAULT_OPSET = 17
CHECK_TOL = 1e-4  # max |onnxruntime - torch fp32| an export must meet on its random check inputs
# each graph's dynamic axes: the batch b of the localiser and the prefix, the passes t of the head
DYNAMIC_AXES = {
    "localizer": {n: {0: "b"} for n in ("image", "heat", "offset", "size")},
    "keypoints_prefix": {"crop": {0: "b"}, "features": {0: "b"}},
    "keypoints_head": {"mask": {0: "t"}, "logits": {0: "t"}},
}


class ExportError(ValueError):
    """A model that cannot be exported, or an export that does not reproduce torch."""


# ------------------------------------------------------------------------------------------------- graphs


class LocalizerGraph(nn.Module):
    """The localiser with tuple outputs (the exporter names them heat, offset, size)."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.net(image)
        return out["heat"], out["offset"], out["size"]


class PrefixGraph(nn.Module):
    """CropNet.forward_prefix: everything before the MC dropout, run once per crop."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, crop: torch.Tensor) -> torch.Tensor:
        return self.net.forward_prefix(crop)["features"]


class HeadGraph(nn.Module):
    """CropNet.forward_suffix with the dropout mask as an input: head(features * mask), features broadcast over
    the t masks. mask = keep / (1 - p) reproduces MCDropout (x * keep / (1 - p)); ones give the eval pass."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.head = net.head

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.head(features * mask)


def _fp32_cpu_eval(net: nn.Module) -> nn.Module:
    """A copy of net in fp32 on the CPU, eval mode, dropout off, NCHW-contiguous parameters."""
    net = copy.deepcopy(net).to("cpu", torch.float32).to(memory_format=torch.contiguous_format).eval()
    for m in net.modules():
        if hasattr(m, "mc_active"):
            m.mc_active = False
            m.generator = None
    return net


def _check_keypoint_net(net: nn.Module) -> None:
    """The head graph rewrites forward_suffix as head(features * mask); refuse a network where that is not
    literally its suffix (a different architecture, or priors the two-stage predict never sends)."""
    from nn_server.nets.common import MCDropout

    missing = [a for a in ("forward_prefix", "head", "dropout") if not hasattr(net, a)]
    if missing:
        raise ExportError(
            f"keypoint network {type(net).__name__} has no {missing}: the ONNX export needs CropNet's "
            "forward_prefix / dropout / head split"
        )
    if not isinstance(net.dropout, MCDropout):
        raise ExportError(f"keypoint network's dropout is a {type(net.dropout).__name__}, not an MCDropout")
    if getattr(net, "uses_priors", False):
        raise ExportError("keypoint network takes prior channels; the two-stage estimator never sends priors")


def _export(graph: nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str],
            dynamic: dict, opset: int) -> None:  # fmt: skip
    with warnings.catch_warnings():
        # The TorchScript-based exporter is deprecated in favour of torch.export's, which needs onnxscript.
        warnings.simplefilter("ignore")
        with torch.no_grad():
            torch.onnx.export(
                graph,
                args,
                str(path),
                input_names=inputs,
                output_names=outputs,
                dynamic_axes=dynamic,
                opset_version=int(opset),
                do_constant_folding=True,
                dynamo=False,
            )


# ------------------------------------------------------------------------------------------------- manifest


def calibration_scale(model: TwoStage) -> float:
    """The global covariance scale TwoStage.predict applies (calibrated=True) when the checkpoint has no
    per-score bins: calibration["scales"]["softmax"], else 1."""
    s = (model.kp.calibration.get("scales") or {}).get("softmax")
    return float(s) if s else 1.0


def calibration_bins(model: TwoStage) -> dict | None:
    """The per-score-bin scales (uncertainty.calibration.fit_binned_scales: {"edges", "scales"}) that
    TwoStage.predict applies instead of the global scale when the checkpoint has them; None when absent."""
    b = model.kp.calibration.get("softmax_bins")
    if not b:
        return None
    return {"edges": [float(e) for e in b["edges"]], "scales": [float(v) for v in b["scales"]]}


# The input conventions every graph shares (the image and crop inputs, the warp that makes them).
INPUT_RULES = {
    "color": "RGB",
    "dtype": "uint8",
    "to_float": "x = pixel / 255 (float32, [0, 1]); no mean/std normalisation",
    "layout": "NCHW",
    "channels_last": "irrelevant: a torch memory layout; the graphs take plain NCHW float32 tensors",
    "pixel_rule": "integer coordinates are pixel centres; pixel i covers [i - 0.5, i + 0.5]",
    "warp": "cv2.warpAffine(src, A, (w, h), INTER_LINEAR, BORDER_CONSTANT 0) where src is the image, "
    "first blurred with cv2.GaussianBlur(sigmaX = 0.6 / sx, sigmaY = 0.6 / sy) on each axis whose "
    "scale s = norm of A's column is below 0.999 (other axis sigma 1e-3)",
}


def _source_part(model: TwoStage, source: str | None) -> dict:
    """Where the export came from: the checkpoint, its networks and their training steps."""
    return {
        "checkpoint": source,
        "keypoint_model": model.kp.model_cfg.name,
        "localizer_model": model.loc.model_cfg.name,
        "keypoint_step": int(model.kp.step_count),
        "localizer_step": int(model.loc.step_count),
        "torch_version": torch.__version__,
    }


def _localizer_part(model: TwoStage) -> dict:
    """The localiser graph's sizes and the rules that turn its outputs into a box (keyloc.decode)."""
    hl, wl = model.config.localizer_hw
    s, c = LOCALIZER_STRIDE, LOCALIZER_CELL_CENTRE
    cells = [hl // s, wl // s]
    return {
        "file": FILES["localizer"],
        "input_hw": [int(hl), int(wl)],
        "inputs": {"image": ["b", 3, int(hl), int(wl)]},
        "outputs": {"heat": ["b", 1, *cells], "offset": ["b", 2, *cells], "size": ["b", 2, *cells]},
        "resize": "A = [[sx, 0, 0.5 sx - 0.5], [0, sy, 0.5 sy - 0.5]], sx = W_in / W_image, "
        "sy = H_in / H_image (pixel edges onto pixel edges)",
        "stride": s,
        "cell_centre": f"cell (x, y) has its centre at input px ({s} x + {c}, {s} y + {c})",
        "score": "sigmoid(heat)",
        "nms": "3x3 max-pool, stride 1, padding 1: a cell is a peak when its score equals the pool's; "
        "peaks are ranked by score (the best is the heat map's maximum)",
        "centre": f"u = {s} x + {c} + offset[0], v = {s} y + {c} + offset[1] (input px)",
        "box_size": "w = exp(size[0]), h = exp(size[1]) (input px pixel extents)",
        "to_image": "u_img = (u - A[0][2]) / A[0][0], w_img = w / A[0][0] (and v, h with row 1)",
        "box": "(u - (w - 1) / 2, v - (h - 1) / 2, u + (w - 1) / 2, v + (h - 1) / 2), pixel centres",
        "min_score": float(model.config.min_score),
        "not_found": "the best peak's score below min_score: the object is absent or not recognisable",
    }


def _crop_part(model: TwoStage) -> dict:
    """The crop rule (keyloc.affine.crop_affine_for_box) and its inverse."""
    return {
        "size": int(model.config.crop_size),
        "side_scale": float(model.config.side_scale),
        "side": "side = side_scale * max(x1 - x0 + 1, y1 - y0 + 1, 2) for the box (x0, y0, x1, y1)",
        "affine": "c = ((x0 + x1) / 2, (y0 + y1) / 2), k = size / side, "
        "A = [[k, 0, -(c_x - side / 2) k - 0.5], [0, k, -(c_y - side / 2) k - 0.5]]: the square "
        "[c - side / 2, c + side / 2] onto the crop's pixel edges [-0.5, size - 0.5]",
        "to_image": "uv_img = A^-1 [uv_crop, 1]; cov_img = D cov_crop D^T with D = (A^-1)[:, :2]",
    }


def _keypoint_network_part(model: TwoStage, feature_channels: int) -> dict:
    """The prefix and head graphs' sizes and the stride rule of their logits."""
    s, crop, c = model.kp.heatmap.stride, model.config.crop_size, int(feature_channels)
    cells = [crop // s, crop // s]
    return {
        "prefix": {
            "file": FILES["keypoints_prefix"],
            "inputs": {"crop": ["b", 3, int(crop), int(crop)]},
            "outputs": {"features": ["b", c, *cells]},
        },
        "head": {
            "file": FILES["keypoints_head"],
            "inputs": {"features": [1, c, *cells], "mask": ["t", c, *cells]},
            "outputs": {"logits": ["t", len(model.keypoint_names), *cells]},
            "computes": "logits = head(features * mask), features broadcast over the t masks",
        },
        "heatmap_stride": int(s),
        "heatmap_hw": cells,
        "cell_to_px": f"crop px = {s} * cell + {(s - 1) / 2} (cell (x, y) centre)",
        "softmax": "per pass and keypoint, a spatial softmax over the h * w cells of the logits",
    }


def _dropout_part(model: TwoStage) -> dict:
    """The head's dropout masks (the caller draws them: no random number generator lives in a graph)."""
    return {
        "p": float(model.kp.model.dropout.p),
        "mask": "mask = keep / (1 - p), keep ~ Bernoulli(1 - p) i.i.d. per element of [t, C, h, w] "
        "(MCDropout's inverted dropout: x * keep / (1 - p))",
        "deterministic": "t = 1 with a mask of ones (dropout off: what torch's eval pass computes)",
        "default_t": 20,
    }


def _decoder_part(model: TwoStage) -> dict:
    """The per-pass decoders (keyloc.decode.decode_softmax) and which one the model uses."""
    return {
        "name": model.config.decoder,
        "choices": list(DECODERS),
        "formulas": {
            "dark": "P = softmax; (mx, my) = argmax P; Newton step on log(max(P, 1e-10)) about it with "
            "central differences (dx, dy, dxx, dyy, dxy = 0.25 (P[+1,+1] - P[+1,-1] - P[-1,+1] + "
            "P[-1,-1]) of log P); the 2-D step when both axes are inside the map, dxx < 0 and "
            "det > 1e-12, else a 1-D step -d/dd on each inside axis with dd < -1e-12; offset clipped "
            "to [-1, 1] cells",
            "local": "the P-weighted mean of the 5x5 cells about the argmax (zero outside the map)",
            "softargmax": "the P-weighted mean over the whole map",
        },
        "per_pass": "decode each pass; uv = mean over the t passes (cells -> crop px by cell_to_px)",
        "score": "the P mass in the 3x3 cells about the argmax, mean over the t passes",
    }


def _covariance_part(model: TwoStage) -> dict:
    """The mixture covariance (keyloc.decode.softmax_mixture) and the calibration that scales it."""
    scale, bins = calibration_scale(model), calibration_bins(model)
    return {
        "method": "softmax_mixture",
        "formula": "per pass i: mean mu_i and covariance S_i of P_i over the cell centres; "
        "Sigma = mean_i S_i + mean_i (mu_i - mu)(mu_i - mu)^T, mu = mean_i mu_i; "
        "cov_crop = stride^2 Sigma + (stride^2 / 12) I (crop px^2); cov_img = D cov_crop D^T",
        "calibration_scale": scale,
        "calibration_bins": bins,
        "calibrated": bins is not None or scale != 1.0,
        "apply": "cov_img * s per keypoint: with calibration_bins, s = scales[j], j = the number of edges "
        "<= the keypoint's score (numpy.digitize); else s = calibration_scale",
    }


def manifest(model: TwoStage, opset: int, feature_channels: int, source: str | None) -> dict:
    """The keyloc_onnx.json of an export (without its "files" checksums): all a runtime needs besides the graphs."""
    from protocol import keyloc_version

    return {
        "format": FORMAT,
        "version": VERSION,
        "keyloc_version": keyloc_version(),
        "opset": int(opset),
        "source": _source_part(model, source),
        "input": dict(INPUT_RULES),
        "localizer": _localizer_part(model),
        "crop": _crop_part(model),
        "keypoint_network": _keypoint_network_part(model, feature_channels),
        "dropout": _dropout_part(model),
        "decoder": _decoder_part(model),
        "covariance": _covariance_part(model),
        "keypoints": {
            "sha256": model.keypoints_sha256,
            "names": list(model.keypoint_names),
            "xyz_m": np.asarray(model.keypoints_xyz, np.float64).tolist(),
        },
        "geometry": {
            **model.geometry.to_dict(),
            "units": "m, model frame",
            "refine_box": "the box of the hull vertices projected at a pose (two_stage.box_from_pose)",
        },
        "pose": {
            "pnp": "ransac+epnp_iterative+lm",
            "ransac_px": 5.0,
            "min_score": 0.0,
            "refine": bool(model.config.refine),
        },
        # the checkpoint's fitted pose confidence (keyloc/convert/confidence.py), null when none was fitted
        "pose_confidence": model.kp.calibration.get("pose_confidence"),
    }


# ------------------------------------------------------------------------------------------------- export


def export_two_stage(
    model: TwoStage,
    out_dir: str | Path,
    opset: int = DEFAULT_OPSET,
    source: str | None = None,
    check: bool = True,
) -> dict:
    """Write the three graphs and keyloc_onnx.json into out_dir; returns the manifest (with "check": the max
    |onnxruntime - torch| per graph output on random inputs when check is True)."""
    if not 11 <= int(opset) <= 21:
        raise ExportError(f"opset must lie in [11, 21], got {opset}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    kp_net = _fp32_cpu_eval(model.kp.model)
    _check_keypoint_net(kp_net)
    loc_net = _fp32_cpu_eval(model.loc.model)
    crop = model.config.crop_size
    hl, wl = model.config.localizer_hw
    g = torch.Generator().manual_seed(0)
    x_loc = torch.rand(1, 3, hl, wl, generator=g)
    x_crop = torch.rand(1, 3, crop, crop, generator=g)
    prefix, head, loc = PrefixGraph(kp_net), HeadGraph(kp_net), LocalizerGraph(loc_net)
    with torch.no_grad():
        feats = prefix(x_crop)
    c = int(feats.shape[1])
    keep = torch.bernoulli(torch.full((2, *feats.shape[1:]), 0.9), generator=g)
    mask = keep / 0.9
    graphs = {
        "localizer": (loc, (x_loc,)),
        "keypoints_prefix": (prefix, (x_crop,)),
        "keypoints_head": (head, (feats, mask)),
    }
    for key, (graph, args) in graphs.items():
        ins, outs = GRAPHS[key]
        _export(graph, args, out / FILES[key], list(ins), list(outs), DYNAMIC_AXES[key], opset)
    man = manifest(model, opset, c, source)
    man["files"] = {k: {"path": v, "sha256": sha256(out / v)} for k, v in FILES.items()}
    if check:
        diffs = check_export(out, model, seed=1)
        worst = max(diffs.values())
        if not worst <= CHECK_TOL:
            raise ExportError(
                f"{out}: onnxruntime differs from torch by {worst:.3g} (> {CHECK_TOL}) on random inputs: {diffs}"
            )
        man["check"] = {"max_abs_diff": diffs, "tolerance": CHECK_TOL, "inputs": "uniform [0, 1), seed 1"}
    tmp = out / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(man, indent=1))
    os.replace(tmp, out / MANIFEST)
    return man


def export_checkpoint(
    path: str | Path, out_dir: str | Path, opset: int = DEFAULT_OPSET, check: bool = True
) -> dict:
    """export_two_stage of a two-stage checkpoint file (CheckpointError when it is not one)."""
    model = TwoStage.from_checkpoint(path)
    return export_two_stage(model, out_dir, opset, source=str(Path(path).resolve()), check=check)


def torch_outputs(model: TwoStage, image: np.ndarray, crop: np.ndarray, mask: np.ndarray) -> dict:
    """fp32 torch outputs of the three graphs' computations: the localiser on image [1, 3, H, W], the prefix on
    crop [1, 3, S, S] and the head on those features with mask [t, C, h, w] (float32 arrays)."""
    kp_net = _fp32_cpu_eval(model.kp.model)
    loc_net = _fp32_cpu_eval(model.loc.model)
    with torch.no_grad():
        lo = loc_net(torch.from_numpy(np.ascontiguousarray(image, np.float32)))
        feats = kp_net.forward_prefix(torch.from_numpy(np.ascontiguousarray(crop, np.float32)))["features"]
        logits = kp_net.head(feats * torch.from_numpy(np.ascontiguousarray(mask, np.float32)))
    return {
        "heat": lo["heat"].numpy(),
        "offset": lo["offset"].numpy(),
        "size": lo["size"].numpy(),
        "features": feats.numpy(),
        "logits": logits.numpy(),
    }


def check_export(out_dir: str | Path, model: TwoStage, seed: int = 1, t: int = 3) -> dict[str, float]:
    """Max |onnxruntime - fp32 torch| of every graph output on uniform random inputs (masks drawn with p)."""
    import onnxruntime as ort

    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    crop = model.config.crop_size
    hl, wl = model.config.localizer_hw
    x_loc = rng.random((1, 3, hl, wl), dtype=np.float32)
    x_crop = rng.random((1, 3, crop, crop), dtype=np.float32)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1

    def session(name: str) -> ort.InferenceSession:
        return ort.InferenceSession(str(out / FILES[name]), opts, providers=["CPUExecutionProvider"])

    heat, offset, size = session("localizer").run(None, {"image": x_loc})
    (feats,) = session("keypoints_prefix").run(None, {"crop": x_crop})
    p = float(model.kp.model.dropout.p)
    keep = rng.random((t, *feats.shape[1:])) >= p
    mask = (keep / (1.0 - p)).astype(np.float32)
    (logits,) = session("keypoints_head").run(None, {"features": feats, "mask": mask})
    ref = torch_outputs(model, x_loc, x_crop, mask)
    got = {"heat": heat, "offset": offset, "size": size, "features": feats, "logits": logits}
    return {k: float(np.abs(got[k].astype(np.float64) - ref[k]).max()) for k in got}
