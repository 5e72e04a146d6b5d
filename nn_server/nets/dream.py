"""DREAM-style baseline (Lee et al. 2020): a VGG-19 encoder, an upsampling decoder and belief maps.

The encoder is torchvision's vgg19_bn features up to conv4_4 (512 channels at 1/8); batch-norm because a plain
VGG from random initialisation trains poorly. The decoder upsamples with (conv3x3-BN-ReLU, x2) blocks to the
output stride (default 4) and ends in K belief maps (Gaussian heatmaps, MSE). An MCDropout (p = 0.1) sits on the
encoder output. `prior_channels` gives "DREAM w/ PK" (3 + K input channels, extra conv1 filters zero-init).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torchvision
from torch import nn

from nn_server.nets.common import (
    MCDropout,
    UpsamplingConfig,
    UpsamplingHeatmapNet,
    register_model,
    widen_first_conv,
)

# vgg19_bn features: index 38 is the ReLU after conv4_4 (stride 8, 512 channels); 39 is the 4th max-pool.
_VGG_CUT = 39


@dataclass(frozen=True)
class DreamConfig(UpsamplingConfig):
    name: str = "dream"
    decoder_features: tuple = (256, 128, 64)

    encoder_stride: ClassVar[int] = 8


@register_model("dream", DreamConfig)
class Dream(UpsamplingHeatmapNet):
    loss_kind = "mse"

    def __init__(self, cfg: DreamConfig) -> None:
        super().__init__(cfg, stride=cfg.output_stride)
        weights = "DEFAULT" if cfg.pretrained else None
        feats = list(torchvision.models.vgg19_bn(weights=weights).features.children())[:_VGG_CUT]
        if self.uses_priors:
            feats[0] = widen_first_conv(feats[0], self.num_keypoints)
        self.encoder = nn.Sequential(*feats)
        self.dropout = MCDropout(cfg.dropout_p)
        self.add_decoder(512, mid_dropout=False)

    def forward_suffix(self, state: dict) -> dict:
        return self.decode(self.dropout(state["f"]), state["hw"])
