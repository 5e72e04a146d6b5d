"""A PK network that has learnt to trust its prior: a tiny hourglass with prior channels, trained in a few seconds
on random-noise images whose keypoints lie exactly at the prior (prior noise 0, no prior dropout). It puts its
heatmap peaks where the prior heatmaps are and ignores the image, like a PK-ROKED fed an exact prior, so that a
test can check everything around the network (the FK prior, its transport, the mapping back to image pixels, PnP
to T_cam_base) against known poses.

Crop mode (the box of the valid prior keypoints, like PK-ROKED's inference), input 96x64 (an arm is tall).
Measured on the 2-core machine: about 3 s for 60 steps; within about 1 input px of the prior on arm-like chains.
One net per configuration per test process (the robot test files share it)."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from nn_server import checkpoint as C
from nn_server.heatmaps import HeatmapSpec
from nn_server.trainer import InputConfig, Sample, TrainConfig, Trainer

INPUT_HW = (96, 64)


def _chain(rng: np.random.Generator, k: int, w: int, h: int) -> np.ndarray:
    """k keypoints along a random walk of 1-25 px steps (an arm's joints: neighbours often a few px apart)."""
    uv = np.empty((k, 2))
    uv[0] = rng.uniform([2, 2], [w - 3, h - 3])
    for j in range(1, k):
        a, r = rng.uniform(0, 2 * np.pi), rng.uniform(1, 25)
        uv[j] = np.clip(uv[j - 1] + r * np.array([np.cos(a), np.sin(a)]), [2, 2], [w - 3, h - 3])
    return uv


@functools.lru_cache(maxsize=2)
def prior_following_net(num_keypoints: int, steps: int = 60, batch: int = 4) -> Trainer:
    """Stride 4, heatmap sigma 4 px, Adam lr 1e-2 with a cosine schedule. Shared: callers must not train it."""
    torch.set_num_threads(1)
    h, w = INPUT_HW
    tr = Trainer(
        {
            "name": "hourglass",
            "num_keypoints": num_keypoints,
            "features": 16,
            "depth": 2,
            "prior_channels": True,
        },
        InputConfig(h, w, mode="crop"),
        HeatmapSpec(4, 4.0),
        TrainConfig(
            batch_size=batch,
            lr=1e-2,
            schedule="cosine",
            total_steps=steps,
            augment=False,
            bf16="off",
            channels_last="off",
            prior_noise_px=0.0,
            prior_dropout=0.0,
        ),
    )
    rng = np.random.default_rng(0)
    vis = np.full(num_keypoints, 3)
    for _ in range(steps):
        tr.train_on(
            [
                Sample(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), _chain(rng, num_keypoints, w, h), vis)
                for _ in range(batch)
            ]  # fmt: skip
        )
    return tr


def save_prior_following_net(path: Path, keypoints_sha256: str, keypoint_names: list[str]) -> Path:
    """The shared net as a checkpoint for a given keypoint set (the shared Trainer itself is left unchanged)."""
    ck = prior_following_net(len(keypoint_names)).checkpoint()
    ck["keypoints_sha256"] = keypoints_sha256
    ck["keypoint_names"] = list(keypoint_names)
    return C.save_checkpoint(path, ck)
