"""ROKED / PK-ROKED (the design paper): a dilated ResNet-50 encoder and an upsampling heatmap decoder.

Encoder: torchvision ResNet-50 up to layer4 with replace_stride_with_dilation=[False, False, True], i.e.
2048 channels at 1/16 of the input (640x480 -> 40x30x2048; stock ResNet-50 gives 1/32). Decoder: log2(16/s)
blocks of (conv3x3-BN-ReLU, x2 bilinear upsampling) to the output stride s (1 as in the paper, 4 by default on
CPU), then a 1x1 conv to K heatmaps. MCDropout (p = 0.1) sits at the mid-layers: on the encoder output and after
every decoder block but the last. The prefix is therefore the whole encoder, which is most of the FLOPs.

PK-ROKED (prior_channels = True) takes 3 + K input channels: conv1 is widened and the extra filters start at
zero, so with ImageNet weights the pretrained response is unchanged at initialisation. Prior dropout (a fraction
of training frames get zeroed prior channels) is the trainer's job (TrainConfig.prior_dropout).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from .common import HeatmapHead, MCDropout, conv_bn_relu, default_init, register_model, widen_first_conv


@dataclass(frozen=True)
class RokedConfig:
    name: str = "roked"
    num_keypoints: int = 8
    output_stride: int = 4
    decoder_features: tuple = (256, 128, 64, 64)  # widths of the upsampling blocks (first ones used)
    pretrained: bool = False  # ImageNet weights for the encoder; never downloaded in tests
    dropout_p: float = 0.1
    prior_channels: bool = False
    logvar_head: bool = False

    def __post_init__(self) -> None:
        if self.output_stride not in (1, 2, 4, 8, 16):
            raise ValueError("output_stride must be one of 1, 2, 4, 8, 16")
        n = int(math.log2(16 // self.output_stride))
        if len(self.decoder_features) < max(n, 1):
            raise ValueError(f"decoder_features needs at least {max(n, 1)} widths")


@register_model("roked", RokedConfig)
class Roked(nn.Module):
    loss_kind = "mse"

    def __init__(self, cfg: RokedConfig) -> None:
        super().__init__()
        self.config = cfg
        self.num_keypoints = k = cfg.num_keypoints
        self.uses_priors = bool(cfg.prior_channels)
        self.in_channels = 3 + (k if self.uses_priors else 0)
        self.stride = cfg.output_stride
        weights = "DEFAULT" if cfg.pretrained else None
        net = torchvision.models.resnet50(weights=weights, replace_stride_with_dilation=[False, False, True])
        if self.uses_priors:
            net.conv1 = widen_first_conv(net.conv1, k)
        self.encoder = nn.Sequential(
            net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4
        )
        n_up = int(math.log2(16 // cfg.output_stride))
        widths = list(cfg.decoder_features[: max(n_up, 1)])
        self.drop_in = MCDropout(cfg.dropout_p)
        blocks, drops = [], []
        cin = 2048
        for i, c in enumerate(widths):
            blocks.append(conv_bn_relu(cin, c))
            drops.append(MCDropout(cfg.dropout_p) if i < len(widths) - 1 else nn.Identity())
            cin = c
        self.n_up = n_up
        self.blocks = nn.ModuleList(blocks)
        self.drops = nn.ModuleList(drops)
        self.head = HeatmapHead(cin, k, cfg.logvar_head)
        default_init(self.blocks)

    def forward_prefix(self, x: torch.Tensor) -> dict:
        return {"f": self.encoder(x), "hw": (int(x.shape[-2]), int(x.shape[-1]))}

    def forward_suffix(self, state: dict) -> dict:
        x = self.drop_in(state["f"])
        h, w = state["hw"]
        for i, (block, drop) in enumerate(zip(self.blocks, self.drops)):
            x = block(x)
            if i < self.n_up:
                size = (h // 16 * 2 ** (i + 1), w // 16 * 2 ** (i + 1))
                x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
            x = drop(x)
        heat, logvar = self.head(x)
        out = {"heatmaps": [heat]}
        if logvar is not None:
            out["logvar"] = logvar
        return out

    def forward(self, x: torch.Tensor) -> dict:
        return self.forward_suffix(self.forward_prefix(x))
