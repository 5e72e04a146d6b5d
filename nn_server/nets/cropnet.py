"""The keypoint stage of the two-stage estimator: a small ResNet-style encoder-decoder on an object crop.

    input 128x128 (+ K prior channels for PK models)
    stem: 3x3 conv stride 2                                  -> 64x64, `stem` channels
    3 stages of `blocks` basic residual blocks (He et al.)   -> 32x32, 16x16, 8x8 with `widths` channels
    decoder: bilinear upsampling + 1x1 lateral skips + 3x3 fuse, up to stride `out_stride` (2: 64x64, 4: 32x32)
    head: MCDropout -> 1x1 conv -> BN -> ReLU -> 1x1 conv to K maps (logits of a spatial softmax per keypoint)

Trained with the trainer's "ce_l1" loss (cross-entropy of the spatial softmax against a normalised Gaussian, plus
L1 of its soft-argmax). The MC dropout sits in the head, so forward_prefix (everything up to the head's input)
runs once and each MC pass costs two 1x1 convolutions: 20 passes add about 10 % to one forward pass.

Measured on the project's 2-core AMD EPYC (AVX2, no native bf16; one thread, fp32 channels_last, batch 16,
128x128, out_stride 2): 0.77 M parameters, 0.46 GFLOP per forward pass, 0.38 s per training step (58 GFLOP/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from nn_server.nets.common import KeylocNet, MCDropout, default_init, register_model


@dataclass(frozen=True)
class CropNetConfig:
    name: str = "cropnet"
    num_keypoints: int = 10
    stem: int = 32
    widths: tuple[int, ...] = (32, 64, 128)
    blocks: int = 2
    decoder: int = 48
    out_stride: int = 2  # 2 (64x64 maps on a 128 input) or 4
    dropout_p: float = 0.1
    prior_channels: bool = False  # PK input: 3 + num_keypoints channels
    l1_weight: float = 0.1  # weight of the soft-argmax L1 (input px) beside the cross-entropy

    def __post_init__(self) -> None:
        if self.out_stride not in (2, 4):
            raise ValueError("out_stride must be 2 or 4")
        if len(self.widths) != 3:
            raise ValueError("widths must hold 3 stage widths (strides 4, 8, 16)")
        for f in ("num_keypoints", "stem", "blocks", "decoder"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"{f} must be >= 1")
        if min(self.widths) < 1:
            raise ValueError("widths must be >= 1")


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.b1 = nn.BatchNorm2d(cout)
        self.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.b2 = nn.BatchNorm2d(cout)
        self.skip = None
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.b1(self.c1(x)), inplace=True)
        y = self.b2(self.c2(y))
        return F.relu(y + (x if self.skip is None else self.skip(x)), inplace=True)


def _fuse(c: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True))


@register_model("cropnet", CropNetConfig)
class CropNet(KeylocNet):
    loss_kind = "ce_l1"

    def __init__(self, cfg: CropNetConfig) -> None:
        super().__init__(cfg, stride=cfg.out_stride)
        self.stem = nn.Sequential(
            nn.Conv2d(self.in_channels, cfg.stem, 3, 2, 1, bias=False),
            nn.BatchNorm2d(cfg.stem),
            nn.ReLU(inplace=True),
        )
        stages, cin = [], cfg.stem
        for c in cfg.widths:
            stages.append(
                nn.Sequential(BasicBlock(cin, c, 2), *[BasicBlock(c, c, 1) for _ in range(cfg.blocks - 1)])
            )
            cin = c
        self.stages = nn.ModuleList(stages)
        d = cfg.decoder
        feats = (cfg.stem, *cfg.widths)  # strides 2, 4, 8, 16
        self.lateral = nn.ModuleList([nn.Conv2d(c, d, 1) for c in feats])
        self.n_up = 3 if cfg.out_stride == 2 else 2
        self.fuse = nn.ModuleList([_fuse(d) for _ in range(self.n_up)])
        self.dropout = MCDropout(cfg.dropout_p)
        self.head = nn.Sequential(
            nn.Conv2d(d, d, 1, bias=False),
            nn.BatchNorm2d(d),
            nn.ReLU(inplace=True),
            nn.Conv2d(d, cfg.num_keypoints, 1),
        )
        default_init(self)
        nn.init.normal_(self.head[-1].weight, std=1e-3)
        nn.init.zeros_(self.head[-1].bias)

    def forward_prefix(self, x: torch.Tensor) -> dict:
        f = self.stem(x)
        feats = [f]
        for st in self.stages:
            f = st(f)
            feats.append(f)
        y = self.lateral[-1](feats[-1])
        for i in range(self.n_up):
            src = feats[-2 - i]
            y = F.interpolate(y, size=src.shape[-2:], mode="bilinear", align_corners=False) + self.lateral[
                -2 - i
            ](src)
            y = self.fuse[i](y)
        return {"features": y}

    def forward_suffix(self, state: dict) -> dict:
        return {"heatmaps": [self.head(self.dropout(state["features"]))]}
