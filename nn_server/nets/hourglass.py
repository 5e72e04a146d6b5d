"""Stacked hourglass (Newell, Yang and Deng 2016): stem to 1/4, depth-d hourglasses of residual modules,
intermediate supervision after every stack.

The default is the thesis's "Hourglass#1" (1 stack, 1 residual block per level) at a CPU-sized width. An
MCDropout (p = 0.1) sits before the bottleneck residual of each stack's innermost level; forward_prefix runs the
stem and the first stack's encoder down to that point (the skip branches included, since they do not depend on
the dropout), so part 2 can run it once and repeat only the suffix.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from nn_server.nets.common import (
    HeatmapHead,
    KeylocNet,
    MCDropout,
    default_init,
    heatmap_outputs,
    register_model,
)


@dataclass(frozen=True)
class HourglassConfig:
    name: str = "hourglass"
    num_keypoints: int = 8
    stacks: int = 1
    blocks: int = 1  # residual modules per hourglass level (and per branch)
    features: int = 64  # hourglass width (Newell: 256; 64 is CPU-sized)
    depth: int = 4
    dropout_p: float = 0.1
    prior_channels: bool = False  # PK input: 3 + num_keypoints channels
    logvar_head: bool = False
    # "batch" (Newell) or "group": GroupNorm is per-sample, so a DDP run equals one process on the whole batch
    norm: str = "batch"

    def __post_init__(self) -> None:
        if self.norm not in ("batch", "group"):
            raise ValueError("norm must be 'batch' or 'group'")
        for f in ("num_keypoints", "stacks", "blocks", "features", "depth"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"{f} must be >= 1")
        if self.features % 2:
            raise ValueError("features must be even")


def norm_layer(c: int, kind: str) -> nn.Module:
    return nn.BatchNorm2d(c) if kind == "batch" else nn.GroupNorm(min(8, c), c)


class Residual(nn.Module):
    """Pre-activation bottleneck residual module (BN-ReLU-1x1, BN-ReLU-3x3, BN-ReLU-1x1) + skip."""

    def __init__(self, cin: int, cout: int, norm: str = "batch") -> None:
        super().__init__()
        mid = max(cout // 2, 1)
        self.body = nn.Sequential(
            norm_layer(cin, norm),
            nn.ReLU(inplace=False),
            nn.Conv2d(cin, mid, 1, bias=False),
            norm_layer(mid, norm),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, padding=1, bias=False),
            norm_layer(mid, norm),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, cout, 1),
        )
        self.skip = nn.Identity() if cin == cout else nn.Conv2d(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x) + self.skip(x)


def _res_seq(n: int, c: int, norm: str = "batch") -> nn.Sequential:
    return nn.Sequential(*[Residual(c, c, norm) for _ in range(n)])


class Hourglass(nn.Module):
    """One hourglass, unrolled by level so that it can be split at the innermost dropout."""

    def __init__(self, depth: int, f: int, blocks: int, dropout_p: float, norm: str = "batch") -> None:
        super().__init__()
        self.depth = depth
        self.up1 = nn.ModuleList([_res_seq(blocks, f, norm) for _ in range(depth)])
        self.low1 = nn.ModuleList([_res_seq(blocks, f, norm) for _ in range(depth)])
        self.low3 = nn.ModuleList([_res_seq(blocks, f, norm) for _ in range(depth)])
        self.dropout = MCDropout(dropout_p)
        self.bottleneck = _res_seq(blocks, f, norm)

    def encode(self, x: torch.Tensor) -> dict:
        skips = []
        for i in range(self.depth):
            skips.append(self.up1[i](x))
            x = F.max_pool2d(x, 2)
            x = self.low1[i](x)
        return {"x": x, "skips": skips}

    def decode(self, state: dict) -> torch.Tensor:
        x = self.bottleneck(self.dropout(state["x"]))
        for i in reversed(range(self.depth)):
            x = self.low3[i](x)
            skip = state["skips"][i]
            x = F.interpolate(x, size=skip.shape[-2:], mode="nearest") + skip
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x))


@register_model("hourglass", HourglassConfig)
class HourglassNet(KeylocNet):
    loss_kind = "mse"

    def __init__(self, cfg: HourglassConfig) -> None:
        super().__init__(cfg, stride=4)
        k = self.num_keypoints
        f = cfg.features
        c1 = max(f // 4, 16)
        c2 = max(f // 2, 16)
        nm = cfg.norm
        self.stem = nn.Sequential(
            nn.Conv2d(self.in_channels, c1, 7, stride=2, padding=3, bias=False),
            norm_layer(c1, nm),
            nn.ReLU(inplace=True),
            Residual(c1, c2, nm),
            nn.MaxPool2d(2),
            Residual(c2, c2, nm),
            Residual(c2, f, nm),
        )
        self.hgs = nn.ModuleList(
            [Hourglass(cfg.depth, f, cfg.blocks, cfg.dropout_p, nm) for _ in range(cfg.stacks)]
        )
        self.post = nn.ModuleList(
            [
                nn.Sequential(
                    _res_seq(cfg.blocks, f, nm),
                    nn.Conv2d(f, f, 1, bias=False),
                    norm_layer(f, nm),
                    nn.ReLU(inplace=True),
                )
                for _ in range(cfg.stacks)
            ]
        )
        self.heads = nn.ModuleList([HeatmapHead(f, k, cfg.logvar_head) for _ in range(cfg.stacks)])
        self.merge_feat = nn.ModuleList([nn.Conv2d(f, f, 1) for _ in range(cfg.stacks - 1)])
        self.merge_heat = nn.ModuleList([nn.Conv2d(k, f, 1) for _ in range(cfg.stacks - 1)])
        default_init(self)
        for h in self.heads:
            h.reset_parameters()

    def forward_prefix(self, x: torch.Tensor) -> dict:
        base = self.stem(x)
        enc = self.hgs[0].encode(base)
        return {"base": base, "x": enc["x"], "skips": enc["skips"]}

    def forward_suffix(self, state: dict) -> dict:
        x = state["base"]
        heatmaps = []
        logvar = None
        for i in range(len(self.hgs)):
            if i == 0:
                y = self.hgs[0].decode({"x": state["x"], "skips": state["skips"]})
            else:
                y = self.hgs[i](x)
            feat = self.post[i](y)
            heat, logvar = self.heads[i](feat)
            heatmaps.append(heat)
            if i < len(self.hgs) - 1:
                x = x + self.merge_feat[i](feat) + self.merge_heat[i](heat)
        return heatmap_outputs(heatmaps, logvar)
