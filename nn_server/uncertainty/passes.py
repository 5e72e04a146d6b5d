"""The t MC-dropout passes of one input decoded to arrays, and their uncalibrated covariances: what prediction
(nn_server.uncertainty.predict) and calibration (nn_server.uncertainty.calibration) both run.

For t passes with dropout active and batch-norm frozen (nn_server.uncertainty.mc_dropout), each pass's final
heatmaps are decoded (nn_server.heatmaps.decode) to input pixels; t = 1 is one deterministic pass (dropout off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from nn_server import heatmaps as hm
from nn_server.uncertainty.covariance import METHODS, explicit, heteroscedastic, moments, moments_paper
from nn_server.uncertainty.hetero import sample_at
from nn_server.uncertainty.mc_dropout import deterministic_forward, mc_forward

DEFAULT_T = 20


@dataclass
class PassArrays:
    """What the t passes produced for one image, in the network input frame (input px unless noted)."""

    samples_uv: np.ndarray  # [t, K, 2] decoded locations, px
    belief: np.ndarray  # [K, h, w] float32, mean of the t heatmaps clipped at 0
    sigma2: np.ndarray | None  # [t, K] exp(logvar) read at each pass's decoded location, px**2
    stride: int
    input_hw: tuple[int, int]

    @property
    def uv(self) -> np.ndarray:
        return self.samples_uv.mean(axis=0)

    @property
    def score(self) -> np.ndarray:
        return self.belief.reshape(self.belief.shape[0], -1).max(axis=1).astype(np.float64)


def heatmap_spec(heatmap_cfg: hm.HeatmapSpec | dict) -> hm.HeatmapSpec:
    """A HeatmapSpec, or one from its dict form."""
    if isinstance(heatmap_cfg, hm.HeatmapSpec):
        return heatmap_cfg
    return hm.HeatmapSpec.from_dict(dict(heatmap_cfg))


def run_passes(
    model: nn.Module,
    x: torch.Tensor,
    spec: hm.HeatmapSpec,
    t: int = DEFAULT_T,
    seed: int = 0,
    chunk: int = 1,
    bf16: bool = False,
) -> PassArrays:
    """t MC passes (t = 1: deterministic) on x [1, C, H, W], decoded to PassArrays."""
    out = (
        deterministic_forward(model, x, bf16=bf16)
        if t == 1
        else mc_forward(model, x, t, seed, chunk, bf16=bf16)
    )
    heat = out.heatmaps[:, 0]  # [t, K, h, w]
    samples, _ = hm.decode(heat, spec.stride, spec.decoder)
    belief = heat.clamp_min(0.0).mean(0).cpu().numpy().astype(np.float32)
    sigma2 = None
    if out.logvar is not None:
        cells = torch.from_numpy(hm.image_to_heatmap(samples, spec.stride)).to(out.logvar)
        sigma2 = torch.exp(sample_at(out.logvar[:, 0], cells)).double().cpu().numpy()
    return PassArrays(samples, belief, sigma2, spec.stride, (int(x.shape[-2]), int(x.shape[-1])))


def raw_covariances(arrays: PassArrays, method: str, obs_var_px2: float | None = None) -> np.ndarray:
    """Uncalibrated covariances [K, 2, 2] (input px**2, network input frame) by ``method``.

    A keypoint with an all-zero belief map (no evidence) gets the variance of a location uniform over the input,
    diag(W**2/12, H**2/12).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    k = arrays.samples_uv.shape[1]
    h_in, w_in = arrays.input_hw
    uninformative = np.diag([w_in**2 / 12.0, h_in**2 / 12.0])
    covs = np.empty((k, 2, 2))
    uv_cells = hm.image_to_heatmap(arrays.uv, arrays.stride)
    for j in range(k):
        if method == "moments":
            c = moments(arrays.belief[j], uv_cells[j], arrays.stride)
        elif method == "moments_paper":
            c = moments_paper(arrays.belief[j], uv_cells[j], arrays.stride)
        elif method == "explicit":
            if obs_var_px2 is None:
                raise ValueError(
                    "method 'explicit' needs obs_var_px2 (tau_obs^-1) from the checkpoint's calibration"
                )
            c = explicit(arrays.samples_uv[:, j], obs_var_px2)
        else:
            if arrays.sigma2 is None:
                raise ValueError("method 'heteroscedastic' needs a model with logvar_head=True")
            c = heteroscedastic(arrays.samples_uv[:, j], arrays.sigma2[:, j])
        covs[j] = uninformative if c is None else c
    return covs
