"""DREAM-style baseline (Lee et al. 2020): a VGG-19 encoder, an upsampling decoder and belief maps.

The encoder is torchvision's vgg19_bn features up to conv4_4 (512 channels at 1/8); batch-norm because a plain
VGG from random initialisation trains poorly. The decoder upsamples with (conv3x3-BN-ReLU, x2) blocks to the
output stride (default 4) and ends in K belief maps (Gaussian heatmaps, MSE). An MCDropout (p = 0.1) sits on the
encoder output. `prior_channels` gives "DREAM w/ PK" (3 + K input channels, extra conv1 filters zero-init).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from .common import HeatmapHead, MCDropout, conv_bn_relu, default_init, register_model, widen_first_conv

# vgg19_bn features: index 38 is the ReLU after conv4_4 (stride 8, 512 channels); 39 is the 4th max-pool.
_VGG_CUT = 39


@dataclass(frozen=True)
class DreamConfig:
    name: str = "dream"
    num_keypoints: int = 8
    output_stride: int = 4
    decoder_features: tuple = (256, 128, 64)
    pretrained: bool = False
    dropout_p: float = 0.1
    prior_channels: bool = False
    logvar_head: bool = False

    def __post_init__(self) -> None:
        if self.output_stride not in (1, 2, 4, 8):
            raise ValueError("output_stride must be one of 1, 2, 4, 8")
        n = int(math.log2(8 // self.output_stride))
        if len(self.decoder_features) < max(n, 1):
            raise ValueError(f"decoder_features needs at least {max(n, 1)} widths")


@register_model("dream", DreamConfig)
class Dream(nn.Module):
    loss_kind = "mse"

    def __init__(self, cfg: DreamConfig) -> None:
        super().__init__()
        self.config = cfg
        self.num_keypoints = k = cfg.num_keypoints
        self.uses_priors = bool(cfg.prior_channels)
        self.in_channels = 3 + (k if self.uses_priors else 0)
        self.stride = cfg.output_stride
        weights = "DEFAULT" if cfg.pretrained else None
        feats = list(torchvision.models.vgg19_bn(weights=weights).features.children())[:_VGG_CUT]
        if self.uses_priors:
            feats[0] = widen_first_conv(feats[0], k)
        self.encoder = nn.Sequential(*feats)
        self.dropout = MCDropout(cfg.dropout_p)
        n_up = int(math.log2(8 // cfg.output_stride))
        widths = list(cfg.decoder_features[: max(n_up, 1)])
        self.n_up = n_up
        blocks, cin = [], 512
        for c in widths:
            blocks.append(conv_bn_relu(cin, c))
            cin = c
        self.blocks = nn.ModuleList(blocks)
        self.head = HeatmapHead(cin, k, cfg.logvar_head)
        default_init(self.blocks)

    def forward_prefix(self, x: torch.Tensor) -> dict:
        return {"f": self.encoder(x), "hw": (int(x.shape[-2]), int(x.shape[-1]))}

    def forward_suffix(self, state: dict) -> dict:
        x = self.dropout(state["f"])
        h, w = state["hw"]
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i < self.n_up:
                size = (h // 8 * 2 ** (i + 1), w // 8 * 2 ** (i + 1))
                x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        heat, logvar = self.head(x)
        out = {"heatmaps": [heat]}
        if logvar is not None:
            out["logvar"] = logvar
        return out

    def forward(self, x: torch.Tensor) -> dict:
        return self.forward_suffix(self.forward_prefix(x))
