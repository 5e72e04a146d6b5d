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

from dataclasses import dataclass
from typing import ClassVar

from nn_server.nets.common import (
    MCDropout,
    UpsamplingConfig,
    UpsamplingHeatmapNet,
    register_model,
    resnet_trunk,
)


@dataclass(frozen=True)
class RokedConfig(UpsamplingConfig):
    name: str = "roked"
    decoder_features: tuple = (256, 128, 64, 64)

    encoder_stride: ClassVar[int] = 16


@register_model("roked", RokedConfig)
class Roked(UpsamplingHeatmapNet):
    loss_kind = "mse"

    def __init__(self, cfg: RokedConfig) -> None:
        super().__init__(cfg, stride=cfg.output_stride)
        extra = self.num_keypoints if self.uses_priors else 0
        self.encoder, cin = resnet_trunk(
            "resnet50", cfg.pretrained, extra, replace_stride_with_dilation=[False, False, True]
        )
        self.drop_in = MCDropout(cfg.dropout_p)
        self.add_decoder(cin, mid_dropout=True)

    def forward_suffix(self, state: dict) -> dict:
        return self.decode(self.drop_in(state["f"]), state["hw"])
