"""ResNet coordinate-regression baseline (the thesis's ResNet baseline): a torchvision ResNet whose classifier
is replaced by a linear layer to 2K numbers, trained with MSE on normalised coordinates.

The regression target is c = (uv + 0.5) / (W, H), the keypoint's position as a fraction of the image extent
(edges at 0 and 1), so uv = c * (W, H) - 0.5. forward_prefix is the convolutional trunk and pooling; an
MCDropout (p = 0.1) precedes the linear layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from nn_server.nets.common import KeylocNet, MCDropout, image_hw, register_model, resnet_trunk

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
class ResNetRegression(KeylocNet):
    loss_kind = "coord_mse"

    def __init__(self, cfg: ResNetRegConfig) -> None:
        super().__init__(cfg, stride=1)  # coordinates are continuous; no heatmap grid
        k = self.num_keypoints
        self.trunk, width = resnet_trunk(cfg.arch, cfg.pretrained, k if self.uses_priors else 0)
        self.dropout = MCDropout(cfg.dropout_p)
        self.fc = nn.Linear(width, 2 * k)
        nn.init.normal_(self.fc.weight, std=1e-3)
        nn.init.constant_(self.fc.bias, 0.5)  # start at the image centre

    def forward_prefix(self, x: torch.Tensor) -> dict:
        f = self.trunk(x)
        return {"f": torch.flatten(f.mean(dim=(2, 3)), 1), "hw": image_hw(x)}

    def forward_suffix(self, state: dict) -> dict:
        c = self.fc(self.dropout(state["f"])).view(-1, self.num_keypoints, 2)
        h, w = state["hw"]
        scale = torch.tensor([w, h], dtype=c.dtype, device=c.device)
        return {"heatmaps": [], "uv": c * scale - 0.5, "coords01": c}
