"""Geometric augmentation keeps image content and keypoints together (nn_server/augment.py)."""

import numpy as np
import pytest

from nn_server import augment as G


def _centroid(img: np.ndarray) -> np.ndarray:
    w = img[..., 0].astype(np.float64)
    ys, xs = np.mgrid[: w.shape[0], : w.shape[1]]
    return np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()


def _dot(hw, uv):
    # float32 so that the check is about geometry, not uint8 rounding of a faint blurred dot
    img = np.zeros((*hw, 3), np.float32)
    img[uv[1], uv[0]] = 1.0
    return img


GEOMS = {
    "resize_up": lambda: (G.resize_affine((48, 40), (96, 120)), (96, 120)),
    "resize_down": lambda: (G.resize_affine((96, 120), (48, 40)), (48, 40)),
    "crop": lambda: (G.crop_affine(np.array([30.2, 25.7]), np.array([40.0, 32.0]), (64, 80)), (64, 80)),
    "rotate_scale_shift": lambda: (
        G.similarity_affine((64, 64), 0.4, 1.3, np.array([3.3, -2.1]), False),
        (64, 64),
    ),
    "flip": lambda: (G.similarity_affine((64, 64), 0.0, 1.0, np.zeros(2), True), (64, 64)),
}


@pytest.mark.parametrize("name", sorted(GEOMS))
@pytest.mark.parametrize("dot", [(20, 27), (31, 33), (25, 17)])
def test_one_pixel_dot_and_its_keypoint_move_together(name, dot):
    if name == "resize_down":
        src_hw = (96, 120)
    elif name == "resize_up":
        src_hw = (48, 40)
    else:
        src_hw = (64, 64)
    A, dst_hw = GEOMS[name]()
    img = _dot(src_hw, dot)
    out = G.warp(img, A, dst_hw)
    kp = G.apply_affine(A, np.array([dot], dtype=np.float64))[0]
    assert out.sum() > 0
    assert np.abs(_centroid(out) - kp).max() < 0.1


def test_random_augment_affine_with_crop_moves_dot_and_keypoint_together():
    rng = np.random.default_rng(0)
    cfg = G.GeometricAug(rotate_deg=30, scale=(0.7, 1.4), translate=0.1, flip_p=0.5)
    for _ in range(20):
        dot = rng.integers(20, 44, size=2)
        img = _dot((64, 64), dot)
        box = G.jitter_box(np.array([10.0, 12.0, 50.0, 52.0]), 0.1, rng)
        c, size = G.square_box(box, 0.1, 1.0)
        A_aug, _ = G.augment_affine((64, 64), rng, cfg)
        A = G.compose(A_aug, G.crop_affine(c, size, (64, 64)))
        out = G.warp(img, A, (64, 64))
        kp = G.apply_affine(A, dot[None].astype(np.float64))[0]
        if not np.all((kp > 2) & (kp < 61)):
            continue  # pushed off the canvas by the shift
        assert np.abs(_centroid(out) - kp).max() < 0.1


def test_resize_affine_maps_pixel_edges_to_pixel_edges():
    A = G.resize_affine((10, 20), (40, 80))
    assert np.allclose(G.apply_affine(A, [[-0.5, -0.5], [19.5, 9.5]]), [[-0.5, -0.5], [79.5, 39.5]])


def test_photometric_is_reproducible_from_the_numpy_rng():
    ph = G.Photometric(G.PhotometricAug(noise_p=1, dropout_p=1, brightness_contrast_p=1, blur_p=1))
    img = np.random.default_rng(1).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    a = ph(img, np.random.default_rng(5))
    b = ph(img, np.random.default_rng(5))
    c = ph(img, np.random.default_rng(6))
    assert a.shape == img.shape and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
