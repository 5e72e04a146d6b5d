"""A tiny heatmap net that really localises, trained in a few seconds on nn_synth's procedural kite frames (a
fresh batch every step, so it learns the coloured corner discs rather than memorising frames).

Measured on this 2-core machine (1 thread): 60 steps of batch 4 take 1.5-3 s and reach a median error of about
1.2 px on held-out 64x64 and 96x128 frames (input = image size)."""

from __future__ import annotations

import torch
from nn_synth import synth_frames

from nn_server.heatmaps import HeatmapSpec
from nn_server.trainer import InputConfig, TrainConfig, Trainer


def train_kite_net(
    hw: tuple[int, int], steps: int = 60, batch: int = 4, model: dict | None = None, **trainer_kw
) -> Trainer:
    """A 16-feature, depth-2 hourglass for the kite's 4 keypoints, input = image size hw, trained with Adam
    (lr 3e-3, cosine) on synth_frames(batch, seed=1000 + step, hw). `model` adds to / overrides the model
    config; trainer_kw (keypoints_sha256, keypoint_names) go to the Trainer."""
    torch.set_num_threads(1)
    tr = Trainer(
        {"name": "hourglass", "num_keypoints": 4, "features": 16, "depth": 2, **(model or {})},
        InputConfig(*hw),
        HeatmapSpec(4, 4.0),
        TrainConfig(
            batch_size=batch,
            lr=3e-3,
            schedule="cosine",
            total_steps=steps,
            augment=False,
            bf16="off",
            channels_last="off",
            hetero_weight=0.0,  # a log-variance head, if any, stays at its initial value (the NLL slows learning)
        ),
        **trainer_kw,
    )
    for i in range(steps):
        tr.train_on(synth_frames(batch, seed=1000 + i, hw=hw))
    return tr
