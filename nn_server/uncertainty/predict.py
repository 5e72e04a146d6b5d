"""MC-dropout keypoint prediction with covariances (the ``predict`` op's numerical core; the passes and the
uncalibrated covariances are nn_server.uncertainty.passes', which calibration shares).

For t passes with dropout active and batch-norm frozen (nn_server.uncertainty.mc_dropout), each pass's final
heatmaps are decoded (nn_server.heatmaps.decode, DARK) to input pixels. Per keypoint:
- uv: the mean over the t decoded locations (PK-ROKED Eq. 1);
- cov: 2x2 in px**2 by the selected method (nn_server.uncertainty.covariance), times the method's calibration
  scale, then carried to the image frame by covariance.to_image_frame when the network saw a crop/resize;
- score: the peak of the belief map B (mean of the t heatmaps, clipped at 0); visible_pred: score >= threshold.
t = 1 is one deterministic pass (dropout off).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

from nn_server import heatmaps as hm
from nn_server.uncertainty.calibration import Calibration
from nn_server.uncertainty.covariance import DEFAULT_TAU, METHODS, PAPER_TAU, to_image_frame
from nn_server.uncertainty.mc_dropout import mc_modules
from nn_server.uncertainty.passes import DEFAULT_T, PassArrays, heatmap_spec, raw_covariances, run_passes  # noqa: F401  (re-exported)

DEFAULT_VISIBLE_THRESHOLD = 0.3


def as_input_tensor(image: np.ndarray | torch.Tensor, model: nn.Module) -> torch.Tensor:
    """[1, C, H, W] float32 on the model's device. A tensor passes through (3-D gets a batch dim); a uint8 HxWxC
    numpy image becomes C x H x W scaled to [0, 1] (callers with other normalisation pass a tensor)."""
    dev = next(model.parameters()).device
    if isinstance(image, torch.Tensor):
        x = image if image.dim() == 4 else image[None]
        if x.dim() != 4 or x.shape[0] != 1:
            raise ValueError(f"image tensor must be [1, C, H, W] or [C, H, W], got {tuple(image.shape)}")
        return x.to(device=dev, dtype=torch.float32)
    a = np.asarray(image)
    if a.ndim != 3 or a.dtype != np.uint8:
        raise ValueError(f"numpy image must be uint8 HxWxC, got {a.dtype} {a.shape}")
    return torch.from_numpy(a).permute(2, 0, 1)[None].to(device=dev, dtype=torch.float32) / 255.0


def _keypoint_list(
    uv: np.ndarray, cov: np.ndarray, score: np.ndarray, names: Sequence[str] | None, visible_threshold: float
) -> list[dict]:
    """The reply's keypoints: name, uv, cov (image px, px²), score and visible_pred (score >= threshold)."""
    k = uv.shape[0]
    if names is not None and len(names) != k:
        raise ValueError(f"names has {len(names)} entries for {k} keypoints")
    return [
        {
            "name": names[j] if names is not None else f"kp{j:02d}",
            "uv": [float(uv[j, 0]), float(uv[j, 1])],
            "cov": cov[j].tolist(),
            "score": float(score[j]),
            "visible_pred": bool(score[j] >= visible_threshold),
        }
        for j in range(k)
    ]


def predict_keypoints(
    model: nn.Module,
    image: np.ndarray | torch.Tensor,
    heatmap_cfg: hm.HeatmapSpec | dict,
    t: int = DEFAULT_T,
    method: str = "moments",
    calibration: Calibration | dict | None = None,
    generator_seed: int = 0,
    return_samples: bool = False,
    return_belief: bool = False,
    names: Sequence[str] | None = None,
    crop_scale: float | Sequence[float] = 1.0,
    crop_offset: Sequence[float] = (0.0, 0.0),
    apply_calibration: bool = True,
    visible_threshold: float = DEFAULT_VISIBLE_THRESHOLD,
    chunk: int = 1,
    bf16: bool = False,
    preprocess: Callable[[np.ndarray], torch.Tensor] | None = None,
) -> dict:
    """Keypoints with covariances for one image.

    image: the network input, a [1, C, H, W] / [C, H, W] tensor (prior channels included for PK models) or a uint8
        HxWx3 array (scaled to [0, 1] unless ``preprocess`` is given).
    crop_scale / crop_offset: how the input was cut from the caller's image (covariance.to_image_frame); the
        defaults mean the input is the image.
    calibration: the checkpoint's ``calibration`` dict (or a Calibration); its scale for ``method`` multiplies the
        covariances when apply_calibration (the default). Without one the covariances are reported uncalibrated.

    chunk: MC passes per suffix call (1 is fastest for full-size models on this CPU; see bench/RESULTS.md).
        The dropout masks depend on (generator_seed, chunk), so both are recorded for reproducibility.

    Returns {"keypoints": [{"name", "uv", "cov", "score", "visible_pred"}], "covariance": {"method", "calibrated",
    "scale", "tau", "t", "p", "seed", "chunk", "bf16", "units"}, "timing_ms": {"nn", "cov"}} plus "samples"
    (float64 [t, K, 2], image px) and "belief" (float32 [K, h, w], heatmap cells) as numpy arrays when asked for.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if t < 1:
        raise ValueError(f"t must be >= 1, got {t}")
    spec = heatmap_spec(heatmap_cfg)
    cal = Calibration.from_dict(calibration) if isinstance(calibration, dict) else calibration
    x = preprocess(image) if (preprocess is not None and isinstance(image, np.ndarray)) else None
    x = as_input_tensor(image if x is None else x, model)

    t0 = time.perf_counter()
    arrays = run_passes(model, x, spec, t, generator_seed, chunk, bf16)
    t1 = time.perf_counter()
    obs_var = cal.obs_var_px2 if cal is not None else None
    covs = raw_covariances(arrays, method, obs_var)
    scale = 1.0
    calibrated = False
    if apply_calibration and cal is not None and method in cal.scales:
        scale = float(cal.scales[method])
        calibrated = True
    covs = covs * scale
    uv_img, cov_img = to_image_frame(arrays.uv, covs, crop_scale, crop_offset)
    t2 = time.perf_counter()

    k = uv_img.shape[0]
    mods = mc_modules(model)
    result: dict = {
        "keypoints": _keypoint_list(uv_img, cov_img, arrays.score, names, visible_threshold),
        "covariance": {
            "method": method,
            "calibrated": calibrated,
            "scale": scale,
            "tau": DEFAULT_TAU if method == "moments" else (PAPER_TAU if method == "moments_paper" else None),
            "t": int(t),
            "p": float(mods[0].p) if (mods and t > 1) else 0.0,
            "seed": int(generator_seed),
            "chunk": int(chunk),
            "bf16": bool(bf16),
            "units": "px^2, image frame",
        },
        "timing_ms": {"nn": 1e3 * (t1 - t0), "cov": 1e3 * (t2 - t1)},
    }
    if return_samples:
        result["samples"] = to_image_frame(
            arrays.samples_uv, np.zeros((t, k, 2, 2)), crop_scale, crop_offset
        )[0]
    if return_belief:
        result["belief"] = arrays.belief
    return result
