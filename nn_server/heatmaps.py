"""Heatmaps: the one place that owns the stride, the sigma and the pixel rule.

Pixel rule (OpenCV, integer coordinates are pixel centres; the functions are keyloc.decode's). A heatmap of
stride s has one cell per s x s block of input pixels; cell (i, j) covers input pixels [s*j, s*j + s - 1]
horizontally, so its centre is at input pixel s*j + (s - 1)/2. Hence

    input pixel (u, v)  ->  heatmap coordinates (x, y) = ((u - (s-1)/2) / s, (v - (s-1)/2) / s)
    heatmap (x, y)      ->  input pixel (u, v)         = (s*x + (s-1)/2, s*y + (s-1)/2)

Targets are unnormalised Gaussians exp(-|p - c|^2 / (2 sigma_c^2)) on the cell grid, with sigma_c = sigma_px / s.

Decoding ("dark", after Zhang et al. 2020, DARK): take the argmax cell m of B, fit a quadratic to log B by
central differences (gradient g, Hessian H over the 3x3 neighbourhood) and step to the maximum of the quadratic,
m - H^-1 g. For a Gaussian target the log is exactly quadratic, so decoding is exact up to float rounding. The
common "argmax + quarter offset towards the higher neighbour" is biased by up to 0.25 cells (0.25*s px).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

# the stride rule and DARK's step are the core package's (keyloc/decode.py), shared with the ONNX runtime
from keyloc.decode import dark_offsets, heatmap_to_image, image_to_heatmap

DECODERS = ("dark", "argmax")


@dataclass(frozen=True)
class HeatmapSpec:
    """Stride (input px per heatmap cell), Gaussian sigma in input px, and the decoder name."""

    stride: int = 4
    sigma_px: float = 8.0
    decoder: str = "dark"

    def __post_init__(self) -> None:
        if int(self.stride) != self.stride or self.stride < 1:
            raise ValueError(f"stride must be a positive integer, got {self.stride}")
        if not self.sigma_px > 0:
            raise ValueError(f"sigma_px must be > 0, got {self.sigma_px}")
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {self.decoder!r}")

    @property
    def sigma_cells(self) -> float:
        return self.sigma_px / self.stride

    def heatmap_size(self, height: int, width: int) -> tuple[int, int]:
        """(h, w) of the heatmap for an input of height x width (both must be divisible by the stride)."""
        if height % self.stride or width % self.stride:
            raise ValueError(f"input {height}x{width} is not divisible by stride {self.stride}")
        return height // self.stride, width // self.stride

    def to_dict(self) -> dict:
        return {"stride": int(self.stride), "sigma_px": float(self.sigma_px), "decoder": self.decoder}

    @classmethod
    def from_dict(cls, d: dict) -> HeatmapSpec:
        known = asdict(cls())
        unknown = set(d) - set(known)
        if unknown:
            raise ValueError(f"unknown heatmap fields {sorted(unknown)}")
        return cls(**{**known, **d})


def render_gaussians(
    uv: np.ndarray,
    valid: np.ndarray | None,
    size_hw: tuple[int, int],
    stride: int,
    sigma_px: float,
) -> np.ndarray:
    """Gaussian targets float32 [K, h, w] for keypoints uv [K, 2] (input px); invalid keypoints get all zeros.

    B_k(x, y) = exp(-((x - x_k)^2 + (y - y_k)^2) / (2 sigma_c^2)),  (x_k, y_k) = image_to_heatmap(uv_k),
    sigma_c = sigma_px / stride. A keypoint outside the map still contributes its in-map tail.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    k = uv.shape[0]
    h, w = size_hw
    valid = np.ones(k, dtype=bool) if valid is None else np.asarray(valid, dtype=bool).reshape(k)
    valid = valid & np.all(np.isfinite(uv), axis=1)
    xy = image_to_heatmap(np.where(valid[:, None], uv, 0.0), stride)
    sc = sigma_px / stride
    xs = np.arange(w, dtype=np.float64)
    ys = np.arange(h, dtype=np.float64)
    gx = np.exp(-((xs[None, :] - xy[:, :1]) ** 2) / (2 * sc * sc))  # [K, w]
    gy = np.exp(-((ys[None, :] - xy[:, 1:]) ** 2) / (2 * sc * sc))  # [K, h]
    out = gy[:, :, None] * gx[:, None, :]
    out[~valid] = 0.0
    return out.astype(np.float32)


def render_gaussians_torch(
    uv: torch.Tensor, valid: torch.Tensor, size_hw: tuple[int, int], stride: int, sigma_px: float
) -> torch.Tensor:
    """Batched torch version of render_gaussians: uv [B, K, 2], valid [B, K] -> float32 [B, K, h, w]."""
    h, w = size_hw
    uv = uv.to(torch.float64)
    valid = valid.to(torch.bool) & torch.isfinite(uv).all(-1)
    xy = (torch.where(valid[..., None], uv, torch.zeros_like(uv)) - (stride - 1) / 2.0) / stride
    sc = sigma_px / stride
    xs = torch.arange(w, dtype=torch.float64, device=uv.device)
    ys = torch.arange(h, dtype=torch.float64, device=uv.device)
    gx = torch.exp(-((xs - xy[..., :1]) ** 2) / (2 * sc * sc))  # [B, K, w]
    gy = torch.exp(-((ys - xy[..., 1:]) ** 2) / (2 * sc * sc))  # [B, K, h]
    out = gy[..., :, None] * gx[..., None, :]
    return (out * valid[..., None, None]).to(torch.float32)


def prior_heatmaps(
    prior_uv: np.ndarray | None,
    prior_valid: np.ndarray | None,
    size_hw: tuple[int, int],
    num_keypoints: int,
    sigma_px: float,
) -> np.ndarray:
    """Prior-knowledge channels float32 [K, H, W] at input resolution (stride 1) from prior_uv / prior_valid.

    No prior (None) gives all-zero channels: PK models are trained with prior dropout so they work without one.
    """
    if prior_uv is None:
        return np.zeros((num_keypoints, *size_hw), dtype=np.float32)
    return render_gaussians(prior_uv, prior_valid, size_hw, 1, sigma_px)


def decode(
    heatmaps: np.ndarray | torch.Tensor, stride: int, decoder: str = "dark"
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel keypoints from heatmaps [..., h, w]: returns (uv [..., 2] float64 in input px, score [...]).

    score is B at the argmax cell. "dark": Newton step on log B (clipped to +-1 cell; an axis whose curvature
    is not negative, or whose neighbour lies outside the map, keeps the argmax coordinate on that axis).
    "argmax": the cell centre of the maximum.
    """
    if decoder not in DECODERS:
        raise ValueError(f"decoder must be one of {DECODERS}, got {decoder!r}")
    if isinstance(heatmaps, torch.Tensor):
        heatmaps = heatmaps.detach().to(torch.float32).cpu().numpy()
    hm = np.asarray(heatmaps, dtype=np.float64)
    lead = hm.shape[:-2]
    h, w = hm.shape[-2:]
    flat = hm.reshape(-1, h, w)
    n = flat.shape[0]
    idx = flat.reshape(n, -1).argmax(axis=1)
    my, mx = np.divmod(idx, w)
    score = flat[np.arange(n), my, mx]
    xy = np.stack([mx, my], axis=1).astype(np.float64)
    if decoder == "dark":
        xy += dark_offsets(flat, mx, my)
    uv = heatmap_to_image(xy, stride)
    return uv.reshape(*lead, 2), score.reshape(lead).astype(np.float64)


def soft_argmax(logits: torch.Tensor, stride: int) -> torch.Tensor:
    """Differentiable expected location under softmax(logits) over each [h, w] map -> uv [..., 2] input px."""
    h, w = logits.shape[-2:]
    p = torch.softmax(logits.flatten(-2).float(), dim=-1).view(*logits.shape[:-2], h, w)
    xs = torch.arange(w, dtype=p.dtype, device=p.device)
    ys = torch.arange(h, dtype=p.dtype, device=p.device)
    x = (p.sum(-2) * xs).sum(-1)
    y = (p.sum(-1) * ys).sum(-1)
    return torch.stack([x, y], dim=-1) * stride + (stride - 1) / 2.0
