"""Keypoint filtering network ("Hourglass#2", after PoseFix, Moon et al. 2019).

Input: the image plus K heatmaps of initial keypoint estimates (3 + K channels, rendered by heatmaps.py from
`prior_uv`). The architecture is the stacked hourglass; the loss differs: softmax cross-entropy between each
output map (as spatial logits) and the normalised Gaussian target, plus L1 between the soft-argmax of the map and
the ground-truth coordinates (loss_kind "ce_l1", implemented in trainer.py). In training, initial estimates are
the prior when one is given, else ground truth perturbed by the configured noise, as PoseFix synthesises them.
"""

from __future__ import annotations

from dataclasses import dataclass

from nn_server.nets.common import register_model
from nn_server.nets.hourglass import HourglassConfig, HourglassNet


@dataclass(frozen=True)
class FilteringConfig(HourglassConfig):
    name: str = "filtering"
    prior_channels: bool = True
    l1_weight: float = 0.1  # weight of the soft-argmax L1 term (px) against the cross-entropy

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.prior_channels:
            raise ValueError("the filtering network needs its prior channels (initial estimates)")


@register_model("filtering", FilteringConfig)
class FilteringNet(HourglassNet):
    loss_kind = "ce_l1"
