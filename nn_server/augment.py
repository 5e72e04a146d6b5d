"""Training-time augmentation: geometric transforms done by keyloc, photometric ones by albumentations.

Geometry follows the pixel-centre rule (integer coordinates are pixel centres, pixel i covers [i - 0.5, i + 0.5]).
Every geometric step is a 2x3 affine A from image pixels to network-input pixels, uv_in = A @ [u, v, 1], and the
image is warped with cv2.warpAffine, which samples dst(p) = src(A^-1 p) on the same pixel-centre grid; so the
image content and the keypoints move together exactly. keyloc does not use albumentations' geometric transforms:
in albumentations 2.0.8, Resize maps keypoints as x*s while the image content moves to (x + 0.5)*s - 0.5.

- resize_affine (keyloc.affine): the full image resized, u' = (u + 0.5) * W'/W - 0.5;
- crop_affine (keyloc.affine) of square_box: a box (padded, grown to the input aspect) resized onto the input;
- augment_affine: rotation, scale and translation about the input centre, and an optional horizontal flip
  (off by default: a mirrored rigid object is a different object, and keypoint identities would need swapping);
- warp (keyloc.affine): applies A (blurring first where A shrinks an axis, to avoid aliasing).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

# the affines and the warp are the core package's (keyloc/affine.py); kept importable under these names
from keyloc.affine import apply_affine, compose, crop_affine, invert, resize_affine, warp  # noqa: F401


@dataclass(frozen=True)
class GeometricAug:
    rotate_deg: float = 15.0  # uniform in [-r, r]
    scale: tuple = (0.8, 1.2)  # uniform scale factor range
    translate: float = 0.1  # uniform shift, fraction of the input size
    flip_p: float = 0.0
    crop_jitter: float = 0.1  # training crops: box centre/size jitter, fraction of the box size

    def to_dict(self) -> dict:
        d = asdict(self)
        d["scale"] = list(self.scale)
        return d


@dataclass(frozen=True)
class PhotometricAug:
    noise_p: float = 0.3
    dropout_p: float = 0.3
    brightness_contrast_p: float = 0.5
    channel_shuffle_p: float = 0.1
    blur_p: float = 0.2

    def to_dict(self) -> dict:
        return asdict(self)


def square_box(box: np.ndarray, pad: float, aspect_wh: float) -> tuple[np.ndarray, np.ndarray]:
    """(centre, size_wh) of box (x0, y0, x1, y1), padded by `pad` of its size on every side and grown to
    width/height = aspect_wh. Box corners are continuous image coordinates."""
    x0, y0, x1, y1 = (float(v) for v in box)
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    w = max(x1 - x0, 1.0) * (1 + 2 * pad)
    h = max(y1 - y0, 1.0) * (1 + 2 * pad)
    if w / h < aspect_wh:
        w = h * aspect_wh
    else:
        h = w / aspect_wh
    return c, np.array([w, h])


def jitter_box(box: np.ndarray, jitter: float, rng: np.random.Generator) -> np.ndarray:
    """Shift the box centre and scale its size by up to `jitter` of its size (like an imperfect detector/prior)."""
    x0, y0, x1, y1 = (float(v) for v in box)
    w, h = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
    cx = (x0 + x1) / 2 + rng.uniform(-jitter, jitter) * w
    cy = (y0 + y1) / 2 + rng.uniform(-jitter, jitter) * h
    s = 1 + rng.uniform(-jitter, jitter)
    return np.array([cx - s * w / 2, cy - s * h / 2, cx + s * w / 2, cy + s * h / 2])


def augment_affine(
    dst_hw: tuple[int, int],
    rng: np.random.Generator,
    cfg: GeometricAug,
) -> tuple[np.ndarray, bool]:
    """A random similarity about the input centre (then an optional flip); returns (A, flipped)."""
    h, w = dst_hw
    th = np.deg2rad(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg))
    s = rng.uniform(cfg.scale[0], cfg.scale[1])
    t = rng.uniform(-cfg.translate, cfg.translate, size=2) * np.array([w, h])
    flipped = bool(rng.random() < cfg.flip_p)
    return similarity_affine(dst_hw, th, s, t, flipped), flipped


def similarity_affine(
    dst_hw: tuple[int, int], theta: float, scale: float, shift: np.ndarray, flip: bool
) -> np.ndarray:
    """x' = s R(theta) (x - c) + c + shift about the centre c = ((W-1)/2, (H-1)/2), then u -> W-1-u if flip."""
    h, w = dst_hw
    cc = np.array([(w - 1) / 2, (h - 1) / 2])
    R = scale * np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    A = np.hstack([R, (cc + np.asarray(shift, dtype=np.float64) - R @ cc)[:, None]])
    if flip:
        A = compose(np.array([[-1.0, 0.0, w - 1.0], [0.0, 1.0, 0.0]]), A)
    return A


class Photometric:
    """The PK-ROKED photometric list through albumentations, reseeded per call from the caller's numpy RNG so
    that a resumed run draws the same augmentations (the numpy state is in the checkpoint)."""

    def __init__(self, cfg: PhotometricAug) -> None:
        import albumentations as A

        self.cfg = cfg
        self.pipeline = A.Compose(
            [
                A.GaussNoise(std_range=(0.02, 0.08), p=cfg.noise_p),
                A.CoarseDropout(
                    num_holes_range=(1, 4),
                    hole_height_range=(0.05, 0.2),
                    hole_width_range=(0.05, 0.2),
                    p=cfg.dropout_p,
                ),
                A.RandomBrightnessContrast(
                    brightness_limit=0.25, contrast_limit=0.25, p=cfg.brightness_contrast_p
                ),
                A.ChannelShuffle(p=cfg.channel_shuffle_p),
                A.GaussianBlur(blur_limit=(3, 5), p=cfg.blur_p),
            ],
            seed=0,
        )

    def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        self.pipeline.set_random_seed(int(rng.integers(0, 2**31 - 1)))
        return self.pipeline(image=image)["image"]
