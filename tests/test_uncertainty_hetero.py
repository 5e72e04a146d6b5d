"""Heteroscedastic NLL (nn_server.uncertainty.hetero): exact values, the minimiser, and a head that learns sigma^2."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from nn_server import heatmaps as hm
from nn_server.uncertainty.hetero import hetero_loss, sample_at

torch.set_num_threads(1)


def test_sample_at_is_bilinear_between_cell_centres():
    m = torch.arange(12, dtype=torch.float32).reshape(1, 1, 3, 4)  # value = 4*row + col
    uv = torch.tensor([[[1.25, 0.5]]])  # col 1.25, row 0.5 -> 4*0.5 + 1.25
    assert sample_at(m, uv).item() == pytest.approx(3.25, abs=1e-6)
    assert sample_at(m, torch.tensor([[[3.0, 2.0]]])).item() == 11.0  # the last cell centre
    assert sample_at(m, torch.tensor([[[9.0, -5.0]]])).item() == 3.0  # border value outside


def test_loss_value_is_half_squared_error_over_variance_plus_log_variance():
    lv = torch.full((1, 2, 4, 4), math.log(2.0))
    pred = torch.tensor([[[1.0, 1.0], [2.0, 2.0]]])
    gt = torch.tensor(
        [[[1.5, 1.0], [2.0, 1.0]]]
    )  # errors in cells (0.5, 0) and (0, 1); stride 2 -> 1 px, 2 px
    e2 = torch.tensor([1.0, 4.0])
    expect = (0.5 * e2 / 2.0 + math.log(2.0)).mean()
    assert hetero_loss(lv, pred, gt, stride=2).item() == pytest.approx(expect.item(), abs=1e-6)
    # Only visible keypoints count.
    vis = torch.tensor([[True, False]])
    assert hetero_loss(lv, pred, gt, 2, vis).item() == pytest.approx(
        0.5 * 1.0 / 2.0 + math.log(2.0), abs=1e-6
    )


def test_gradient_vanishes_at_per_axis_variance():
    # d/dL [1/2 |e|^2 e^-L + L] = 0  at  sigma^2 = e^L = |e|^2 / 2.
    e = torch.tensor([[[3.0, 4.0]]])  # |e|^2 = 25 (stride 1)
    lv = torch.full((1, 1, 5, 5), math.log(12.5), requires_grad=True)
    hetero_loss(lv, torch.zeros(1, 1, 2) + 2.0, torch.zeros(1, 1, 2) + 2.0 - e, stride=1).backward()
    assert abs(lv.grad.sum().item()) < 1e-6


STRIDE = 2
SIZE = 16


def sigma_px(brightness: np.ndarray) -> np.ndarray:
    """Truth: the location noise std grows with the local image brightness."""
    return 0.3 + 2.0 * brightness


def noisy_frames(n: int, rng: np.random.Generator):
    """Images whose left and right halves have brightness b1, b2; a keypoint in one half, its label perturbed by
    N(0, sigma(b)^2 I) px, with b the brightness where the keypoint is."""
    b = rng.uniform(0, 1, (n, 2))
    img = np.zeros((n, 1, SIZE, SIZE))
    img[:, 0, :, : SIZE // 2] = b[:, 0, None, None]
    img[:, 0, :, SIZE // 2 :] = b[:, 1, None, None]
    side = rng.integers(0, 2, n)
    u = np.where(side == 0, rng.uniform(1, SIZE // 2 - 2, n), rng.uniform(SIZE // 2 + 1, SIZE - 2, n))
    v = rng.uniform(1, SIZE - 2, n)
    sig = sigma_px(b[np.arange(n), side])
    pred_px = np.stack([u, v], -1)[:, None]
    gt_px = pred_px + sig[:, None, None] * rng.standard_normal((n, 1, 2))
    cells = [torch.from_numpy(hm.image_to_heatmap(p, STRIDE)).float() for p in (pred_px, gt_px)]
    return torch.from_numpy(img).float(), cells[0], cells[1], sig


def test_log_variance_head_learns_known_heteroscedastic_noise():
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    head = nn.Sequential(
        nn.AvgPool2d(STRIDE),
        nn.Conv2d(1, 16, 1),
        nn.ReLU(),
        nn.Conv2d(16, 16, 1),
        nn.ReLU(),
        nn.Conv2d(16, 1, 1),
    )
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    for _ in range(400):
        x, pred, gt, _ = noisy_frames(96, rng)
        loss = hetero_loss(head(x), pred, gt, STRIDE)
        opt.zero_grad()
        loss.backward()
        opt.step()
    x, pred, _, sig = noisy_frames(2000, np.random.default_rng(1))
    with torch.no_grad():
        s2 = torch.exp(sample_at(head(x), pred))[:, 0].numpy()
    rel = np.abs(s2 / sig**2 - 1.0)
    assert np.median(rel) <= 0.30
    # The variance spans a 2.3**2/0.3**2 = 59x range; a constant prediction would be far off for most keypoints.
    assert np.corrcoef(np.log(s2), np.log(sig**2))[0, 1] > 0.9
