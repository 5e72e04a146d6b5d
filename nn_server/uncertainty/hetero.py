"""Heteroscedastic (aleatoric) keypoint noise: the Gaussian NLL loss of the log-variance head (Kendall & Gal 2017).

The head predicts a dense map L = log sigma**2 per keypoint, sigma**2 in input px**2, the *per-axis* variance of
the decoded location. It is read at the decoded location by bilinear interpolation between cell centres. For an
isotropic 2-D Gaussian with per-axis variance sigma**2 the negative log-likelihood of the error e (px) is

    -log N(e; 0, sigma**2 I) = 1/2 * |e|**2 / sigma**2 + log sigma**2 + log(2 pi),

i.e. the sum over the two axes of (1/2 e_a**2 / sigma**2 + 1/2 log sigma**2). keyloc drops the constant:

    loss = mean over visible keypoints of  1/2 * |e|**2 * exp(-L) + L.

Its minimiser is sigma**2 = |e|**2 / 2 = E[e_u**2] = E[e_v**2] (per-axis), which is what the
``heteroscedastic`` covariance adds as sigma**2 * I.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def sample_at(maps: torch.Tensor, uv_cells: torch.Tensor) -> torch.Tensor:
    """Bilinear read of maps [B, K, h, w] at per-keypoint cell coordinates uv_cells [B, K, 2] -> [B, K].

    Cell (i, j)'s value sits at cell coordinate (u, v) = (j, i) (the heatmap pixel-centre rule); outside the map
    the border value is used. Differentiable in ``maps`` (and in uv_cells where it requires grad).
    """
    if maps.dim() != 4 or uv_cells.shape != (*maps.shape[:2], 2):
        raise ValueError(
            f"maps must be [B, K, h, w] and uv_cells [B, K, 2]; got {maps.shape}, {uv_cells.shape}"
        )
    b, k, h, w = maps.shape
    uv = uv_cells.to(maps.dtype)
    # grid_sample with align_corners=True maps -1 / +1 to the centres of the first / last cell.
    gx = 2.0 * uv[..., 0] / max(w - 1, 1) - 1.0
    gy = 2.0 * uv[..., 1] / max(h - 1, 1) - 1.0
    grid = torch.stack([gx, gy], dim=-1).reshape(b * k, 1, 1, 2)
    out = F.grid_sample(
        maps.reshape(b * k, 1, h, w), grid, mode="bilinear", padding_mode="border", align_corners=True
    )
    return out.reshape(b, k)


def hetero_loss(
    logvar_map: torch.Tensor,
    uv_pred_cells: torch.Tensor,
    uv_gt_cells: torch.Tensor,
    stride: int,
    visible: torch.Tensor | None = None,
) -> torch.Tensor:
    """Gaussian NLL 1/2 |e|**2 / sigma**2 + log sigma**2 of the decoded-location error, mean over visible keypoints.

    logvar_map: [B, K, h, w], log sigma**2 with sigma**2 in input px**2.
    uv_pred_cells: [B, K, 2] decoded locations in cell coordinates (e.g. nn_server.heatmaps.decode of the
        heatmaps, converted with image_to_heatmap). Treated as a constant: the heatmaps are trained by their own
        loss, and the variance must describe the error of the decoder actually used at inference (DARK), which is
        not differentiable.
    uv_gt_cells: [B, K, 2] ground truth in cell coordinates. e = stride * (pred - gt) px.
    visible: [B, K] bool, the keypoints that count (None: all). Returns 0 (with grad) when none is visible.
    """
    pred = uv_pred_cells.detach().to(logvar_map.dtype)
    gt = uv_gt_cells.to(logvar_map.dtype)
    e2 = ((pred - gt) * float(stride)).pow(2).sum(-1)  # |e|**2, px**2
    lv = sample_at(logvar_map, pred)
    nll = 0.5 * e2 * torch.exp(-lv) + lv
    if visible is None:
        return nll.mean()
    m = visible.to(nll.dtype)
    return (nll * m).sum() / m.sum().clamp_min(1.0)
