"""Heatmap pixel rule, Gaussian targets and DARK decoding (nn_server/heatmaps.py)."""

import numpy as np
import pytest
import torch

from nn_server import heatmaps as H


@pytest.mark.parametrize("stride", [1, 2, 4, 8])
def test_encode_decode_round_trip_within_0p1_px(stride):
    rng = np.random.default_rng(stride)
    size = 256
    h = w = size // stride
    sigma_px = 2.0 * stride
    margin = 3 * sigma_px
    uv = rng.uniform(margin, size - 1 - margin, size=(50, 2))
    maps = H.render_gaussians(uv, None, (h, w), stride, sigma_px)
    dec, score = H.decode(maps, stride)
    assert np.abs(dec - uv).max() < 0.1
    assert np.all(score > 0.8)


@pytest.mark.parametrize("stride", [1, 2, 4, 8])
def test_peak_cell_is_the_cell_whose_pixel_block_centre_is_nearest(stride):
    # Independent of heatmaps.image_to_heatmap: a cell's centre is the mean of the input pixel indices it covers.
    rng = np.random.default_rng(10 + stride)
    size = 128
    n = size // stride
    centres = np.array([np.arange(stride * j, stride * j + stride).mean() for j in range(n)])
    for uv in rng.uniform(8, size - 9, size=(40, 2)):
        maps = H.render_gaussians(uv[None], None, (n, n), stride, 1.5 * stride)
        peak = np.unravel_index(np.argmax(maps[0]), maps[0].shape)
        expected = (np.argmin(np.abs(centres - uv[1])), np.argmin(np.abs(centres - uv[0])))
        assert peak == expected


def test_pixel_rule_formula():
    assert np.allclose(H.image_to_heatmap([[0.0, 0.0]], 4), [[-0.375, -0.375]])
    assert np.allclose(H.image_to_heatmap([[1.5, 5.5]], 4), [[0.0, 1.0]])
    assert np.allclose(H.heatmap_to_image(H.image_to_heatmap([[13.25, 7.0]], 8), 8), [[13.25, 7.0]])


@pytest.mark.parametrize("stride", [1, 4])
def test_keypoint_three_sigma_from_border(stride):
    size = 128
    n = size // stride
    sigma_px = 2.0 * stride
    sc = sigma_px / stride
    # heatmap coordinates exactly 3 sigma from the left/top and from the right/bottom border cell
    xy = np.array([[3 * sc, 3 * sc], [n - 1 - 3 * sc, n - 1 - 3 * sc], [3 * sc + 0.3, n - 1 - 3 * sc - 0.4]])
    uv = H.heatmap_to_image(xy, stride)
    maps = H.render_gaussians(uv, None, (n, n), stride, sigma_px)
    dec, _ = H.decode(maps, stride)
    assert np.abs(dec - uv).max() < 0.1


def test_argmax_decoder_is_biased_and_dark_is_not():
    stride = 4
    uv = H.heatmap_to_image(np.array([[8.4, 10.0]]), stride)  # 0.4 cells right of cell (8, 10)'s centre
    maps = H.render_gaussians(uv, None, (32, 32), stride, 8.0)
    am, _ = H.decode(maps, stride, "argmax")
    dk, _ = H.decode(maps, stride, "dark")
    assert np.allclose(am, [[8 * 4 + 1.5, 10 * 4 + 1.5]])
    assert np.abs(am - uv).max() > 0.39 * stride
    assert np.abs(dk - uv).max() < 1e-6


def test_invalid_keypoints_render_zero_and_torch_matches_numpy():
    rng = np.random.default_rng(3)
    uv = rng.uniform(0, 63, size=(2, 5, 2))
    valid = np.array([[1, 1, 0, 1, 1], [0, 1, 1, 1, 0]], dtype=bool)
    t = H.render_gaussians_torch(torch.from_numpy(uv), torch.from_numpy(valid), (16, 16), 4, 6.0).numpy()
    for b in range(2):
        n = H.render_gaussians(uv[b], valid[b], (16, 16), 4, 6.0)
        assert np.allclose(t[b], n, atol=1e-6)
        assert np.all(n[~valid[b]] == 0)


def test_prior_heatmaps_at_input_resolution():
    prior = np.array([[10.0, 20.0], [30.0, 5.0]])
    maps = H.prior_heatmaps(prior, np.array([True, False]), (32, 48), 2, 3.0)
    assert maps.shape == (2, 32, 48)
    assert np.unravel_index(np.argmax(maps[0]), maps[0].shape) == (20, 10)
    assert maps[1].max() == 0
    assert H.prior_heatmaps(None, None, (32, 48), 2, 3.0).max() == 0


def test_soft_argmax_of_peaked_logits_is_the_cell_centre():
    logits = torch.full((1, 1, 8, 8), -50.0)
    logits[0, 0, 5, 2] = 50.0
    uv = H.soft_argmax(logits, 4)
    assert torch.allclose(uv, torch.tensor([[[2 * 4 + 1.5, 5 * 4 + 1.5]]]))
