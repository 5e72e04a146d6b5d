"""ResNet coordinate-regression baseline (the thesis's ResNet baseline): a torchvision ResNet whose classifier
is replaced by a linear layer to 2K numbers, trained with MSE on normalised coordinates.

The regression target is c = (uv + 0.5) / (W, H), the keypoint's position as a fraction of the image extent
(edges at 0 and 1), so uv = c * (W, H) - 0.5. forward_prefix is the convolutional trunk and pooling; an
MCDropout (p = 0.1) precedes the linear layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torchvision
from torch import nn

from .common import MCDropout, register_model, widen_first_conv

ARCHS = ("resnet18", "resnet34", "resnet50")


@dataclass(frozen=True)
class ResNetRegConfig:
    name: str = "resnet_reg"
    num_keypoints: int = 8
    arch: str = "resnet18"
    pretrained: bool = False  # ImageNet weights; never downloaded in tests
    dropout_p: float = 0.1
    prior_channels: bool = False

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}")
        if self.num_keypoints < 1:
            raise ValueError("num_keypoints must be >= 1")


@register_model("resnet_reg", ResNetRegConfig)
class ResNetRegression(nn.Module):
    loss_kind = "coord_mse"

    def __init__(self, cfg: ResNetRegConfig) -> None:
        super().__init__()
        self.config = cfg
        self.num_keypoints = k = cfg.num_keypoints
        self.uses_priors = bool(cfg.prior_channels)
        self.in_channels = 3 + (k if self.uses_priors else 0)
        self.stride = 1  # coordinates are continuous; no heatmap grid
        weights = "DEFAULT" if cfg.pretrained else None
        net = getattr(torchvision.models, cfg.arch)(weights=weights)
        if self.uses_priors:
            net.conv1 = widen_first_conv(net.conv1, k)
        self.trunk = nn.Sequential(
            net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4
        )
        self.dropout = MCDropout(cfg.dropout_p)
        self.fc = nn.Linear(net.fc.in_features, 2 * k)
        nn.init.normal_(self.fc.weight, std=1e-3)
        nn.init.constant_(self.fc.bias, 0.5)  # start at the image centre

    def forward_prefix(self, x: torch.Tensor) -> dict:
        f = self.trunk(x)
        return {"f": torch.flatten(f.mean(dim=(2, 3)), 1), "hw": (int(x.shape[-2]), int(x.shape[-1]))}

    def forward_suffix(self, state: dict) -> dict:
        c = self.fc(self.dropout(state["f"])).view(-1, self.num_keypoints, 2)
        h, w = state["hw"]
        scale = torch.tensor([w, h], dtype=c.dtype, device=c.device)
        return {"heatmaps": [], "uv": c * scale - 0.5, "coords01": c}

    def forward(self, x: torch.Tensor) -> dict:
        return self.forward_suffix(self.forward_prefix(x))
