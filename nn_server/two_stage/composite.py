"""Compositing on the training side: a pool view (the object alone, rendered once) onto a new background, with
occluders, distractors and camera effects, straight into the network's input (a crop or the downscaled image).

Plain functions over numpy arrays. The geometry is one 2x3 affine A from full-image pixels to output pixels
(nn_server.augment's pixel-centre rule): the patch goes through A composed with its origin shift, warped by
augment.warp (the same function that cuts crops from real images at inference, anti-aliasing included), and
the keypoints through A; so a crop of a composite equals, on the object's silhouette, a render with the crop's
camera K' = [A; 0 0 1] K, and its labels equal that camera's projection (tests/test_composite.py).

- Background: a procedural image made at the output size (keyloc.control.backgrounds' generators), or
  a crop of a photo from a PhotoBank (`--backgrounds DIR`), scaled and flipped at random.
- Distractors (behind the object) and occluders (over it): random filled shapes (ellipses, polygons, bars) in a
  flat colour, a procedural texture or a photo patch; or, when other objects' pools are given, views of other
  objects. A keypoint whose pixel an occluder covers becomes vis 1 (occluded by another object); a
  self-occluded keypoint stays 2.
- Pixels of the output that fall outside the full image are black, as in a crop of a real image near its
  border (augment.warp pads with 0).
- Camera effects on the whole composite: brightness, contrast, a per-channel tint (no hue rotation: on a
  textured model the colours tell faces apart), Gaussian blur and noise.

Measured cost here: about 1.2 ms of one core per 128x128 crop (bench/composite.py).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from keyloc.affine import crop_affine_for_box, crop_side  # noqa: F401  (kept importable here)
from keyloc.pixels import Vis, in_pixel_range, on_image
from nn_server import augment as G


@dataclass(frozen=True)
class CompositeConfig:
    """The training-time randomization of composites (every range uniform unless its name says log)."""

    occluder_p: float = 0.6  # probability that a composite gets occluders over the object
    n_occluders: tuple[int, int] = (1, 2)
    occluder_size: tuple[float, float] = (0.15, 0.45)  # shape radius / object box side
    distractor_p: float = 0.5
    n_distractors: tuple[int, int] = (1, 3)
    distractor_size: tuple[float, float] = (0.3, 1.0)  # shape radius / object box side
    photo_p: float = 0.6  # background from the PhotoBank, when one is given
    blur_p: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.2)  # output px
    noise_p: float = 0.5
    noise_sigma: tuple[float, float] = (1.0, 8.0)  # grey levels
    brightness: float = 0.25  # additive, fraction of 255
    contrast: float = 0.25  # multiplicative, 1 +- this
    tint: float = 0.12  # per-channel gain 1 +- this

    def __post_init__(self) -> None:
        for name in ("occluder_p", "distractor_p", "photo_p", "blur_p", "noise_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"CompositeConfig.{name}: must be a probability in [0, 1]")
        for name in (
            "n_occluders",
            "n_distractors",
            "occluder_size",
            "distractor_size",
            "blur_sigma",
            "noise_sigma",
        ):
            lo, hi = getattr(self, name)
            if lo > hi or lo < 0:
                raise ValueError(f"CompositeConfig.{name}: need 0 <= lo <= hi, got {lo}, {hi}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict | None) -> CompositeConfig:
        d = dict(d or {})
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown CompositeConfig fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


@dataclass
class Composite:
    """One network input with its labels, in output pixels."""

    image: np.ndarray  # uint8 [h, w, 3]
    uv: np.ndarray  # [K, 2] float64 output px
    vis: np.ndarray  # [K] int64 keyloc codes (0 also where a keypoint leaves the output)
    A: np.ndarray  # [2, 3] full image px -> output px
    box: np.ndarray  # [4] the object's amodal box in output px (x_min, y_min, x_max, y_max)
    occluder: np.ndarray | None = None  # bool [h, w]: pixels the occluders cover (None: no occluder)


# ------------------------------------------------------------------------------------------------ geometry
# The crop rule (crop_side, crop_affine_for_box) is the core package's: keyloc/affine.py.


def shift_affine(A: np.ndarray, origin: tuple[int, int]) -> np.ndarray:
    """A applied after the shift patch px -> full px (x + x0, y + y0)."""
    A = np.asarray(A, np.float64)
    out = A.copy()
    out[:, 2] = A[:, 2] + A[:, :2] @ np.asarray(origin, np.float64)
    return out


def inside_out(uv: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    h, w = out_hw
    return on_image(uv, w, h)


def image_region_mask(
    A: np.ndarray, image_size: tuple[int, int], out_hw: tuple[int, int]
) -> np.ndarray | None:
    """bool [h, w]: output pixels whose centre maps inside the full image [-0.5, W - 0.5) x [-0.5, H - 0.5);
    None when all of them do. A must be axis-aligned (scale and shift), as every crop and resize is."""
    h, w = out_hw
    W, H = image_size
    sx, sy = A[0, 0], A[1, 1]
    u = (np.arange(w) - A[0, 2]) / sx
    v = (np.arange(h) - A[1, 2]) / sy
    cu = in_pixel_range(u, W)
    cv_ = in_pixel_range(v, H)
    if cu.all() and cv_.all():
        return None
    return cv_[:, None] & cu[None, :]


# ------------------------------------------------------------------------------------------------ sources


def procedural_background(rng: np.random.Generator, out_hw: tuple[int, int]) -> np.ndarray:
    """A procedural background made at the output size (solid, gradient, noise or texture)."""
    from keyloc.control.backgrounds import procedural, sample_procedural_params
    from keyloc.control.randomize import PROCEDURAL_KINDS

    kind = PROCEDURAL_KINDS[int(rng.integers(len(PROCEDURAL_KINDS)))]
    params = sample_procedural_params(kind, rng)
    if "base_cell_px" in params:
        params["base_cell_px"] = max(4.0, params["base_cell_px"] * out_hw[1] / 320.0)
    return procedural(kind, int(rng.integers(0, 2**31 - 1)), params, out_hw[1], out_hw[0])


def random_crop(
    image: np.ndarray, rng: np.random.Generator, out_hw: tuple[int, int], zoom: float = 3.0
) -> np.ndarray:
    """A random window of `image` scaled to cover out_hw (1 to `zoom` times the covering scale), maybe
    mirrored. Bilinear without pre-filtering: a background's aliasing is one more kind of clutter."""
    h, w = out_hw
    ph, pw = image.shape[:2]
    s = max(w / pw, h / ph) * math.exp(rng.uniform(0.0, math.log(zoom)))
    x0 = rng.uniform(0.0, max(pw * s - w, 0.0))
    y0 = rng.uniform(0.0, max(ph * s - h, 0.0))
    flip = rng.uniform() < 0.5
    sx = -s if flip else s
    ox = (w - 1) + x0 - 0.5 * s + 0.5 if flip else -x0 + 0.5 * s - 0.5
    A = np.array([[sx, 0.0, ox], [0.0, s, -y0 + 0.5 * s - 0.5]])
    return cv2.warpAffine(image, A, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


class ProceduralBank:
    """Procedural backgrounds made once at `size` (a bank of n) and then cropped, scaled and mirrored at random;
    one bank image is remade every `refresh_every` draws, so the bank keeps changing. Making a noise image costs
    about 1 ms, a crop of a banked one 0.05 ms."""

    def __init__(self, seed: int = 0, n: int = 256, size: int = 192, refresh_every: int = 8) -> None:
        self.rng = np.random.default_rng(seed)
        self.size = size
        self.refresh_every = refresh_every
        self.images = [procedural_background(self.rng, (size, size)) for _ in range(n)]
        self.draws = 0

    def sample(self, rng: np.random.Generator, out_hw: tuple[int, int]) -> np.ndarray:
        self.draws += 1
        if self.refresh_every and self.draws % self.refresh_every == 0:
            k = int(self.rng.integers(len(self.images)))
            self.images[k] = procedural_background(self.rng, (self.size, self.size))
        return random_crop(self.images[int(rng.integers(len(self.images)))], rng, out_hw, zoom=2.0)


class PhotoBank:
    """Background photos from a folder (any depth), decoded once and kept at most `max_side` px on their long
    side, then cropped at random. Raises ValueError naming the folder when it holds no readable image."""

    def __init__(self, folder: str, max_side: int = 640) -> None:
        from keyloc.control.backgrounds import PHOTO_EXTENSIONS

        self.folder = folder
        paths = []
        for dirpath, dirnames, files in os.walk(folder):
            dirnames.sort()
            paths += [os.path.join(dirpath, f) for f in sorted(files) if f.lower().endswith(PHOTO_EXTENSIONS)]
        self.images: list[np.ndarray] = []
        for p in paths:
            im = cv2.imread(p, cv2.IMREAD_COLOR)
            if im is None:
                continue
            s = max_side / max(im.shape[:2])
            if s < 1.0:
                im = cv2.resize(
                    im, (round(im.shape[1] * s), round(im.shape[0] * s)), interpolation=cv2.INTER_AREA
                )
            self.images.append(np.ascontiguousarray(im[:, :, ::-1]))
        if not self.images:
            raise ValueError(f"--backgrounds {folder}: no readable image ({', '.join(PHOTO_EXTENSIONS)})")

    def __len__(self) -> int:
        return len(self.images)

    def sample(self, rng: np.random.Generator, out_hw: tuple[int, int]) -> np.ndarray:
        """A random crop of a random photo (random_crop)."""
        return random_crop(self.images[int(rng.integers(len(self.images)))], rng, out_hw)


class Backdrops:
    """Everything composites draw from besides the view: the procedural bank, an optional PhotoBank and a bank
    of Gaussian noise (drawing 50k normal numbers per crop would cost more than the rest of the composite)."""

    def __init__(self, photos: PhotoBank | None = None, seed: int = 0, bank_size: int = 256) -> None:
        self.procedural = ProceduralBank(seed, n=bank_size)
        self.photos = photos
        self.noise = np.random.default_rng(seed + 1).standard_normal(1 << 20).astype(np.float32)

    def background(self, rng: np.random.Generator, out_hw: tuple[int, int], photo_p: float) -> np.ndarray:
        if self.photos is not None and rng.uniform() < photo_p:
            return self.photos.sample(rng, out_hw)
        return self.procedural.sample(rng, out_hw)

    def fill(self, rng: np.random.Generator, out_hw: tuple[int, int]) -> np.ndarray:
        """What a shape is filled with: a photo patch, a procedural texture or a flat colour."""
        r = rng.uniform()
        if self.photos is not None and r < 0.3:
            return self.photos.sample(rng, out_hw)
        if r < 0.7:
            return self.procedural.sample(rng, out_hw)
        return np.broadcast_to(rng.integers(0, 256, size=3).astype(np.uint8), (*out_hw, 3))

    def gaussian(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        n = int(np.prod(shape))
        k = int(rng.integers(0, len(self.noise) - n))
        return self.noise[k : k + n].reshape(shape)


# ------------------------------------------------------------------------------------------------ shapes


def shape_mask(
    rng: np.random.Generator, out_hw: tuple[int, int], centre: np.ndarray, radius: float
) -> np.ndarray:
    """bool [h, w] mask of an ellipse, a random star-shaped polygon or a bar about `centre`."""
    h, w = out_hw
    m = np.zeros((h, w), np.uint8)
    kind = int(rng.integers(3))
    cx, cy = float(centre[0]), float(centre[1])
    if kind == 0:
        axes = (max(1, int(radius * rng.uniform(0.5, 1.0))), max(1, int(radius * rng.uniform(0.3, 1.0))))
        cv2.ellipse(m, (int(round(cx)), int(round(cy))), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    else:
        if kind == 1:
            n = int(rng.integers(3, 9))
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            rad = radius * rng.uniform(0.4, 1.0, n)
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], axis=1)
        else:
            a = rng.uniform(0, np.pi)
            d = np.array([np.cos(a), np.sin(a)]) * radius
            n_ = np.array([-d[1], d[0]]) * rng.uniform(0.15, 0.5)
            c = np.array([cx, cy])
            pts = np.stack([c + d + n_, c - d + n_, c - d - n_, c + d - n_])
        cv2.fillPoly(m, [np.round(pts).astype(np.int32)], 1)
    return m.astype(bool)


def paste_view(img: np.ndarray, view, A: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Composite a pool view (premultiplied RGBA: black outside the silhouette) over img through A, in place;
    returns its coverage alpha (uint8 [h, w], 0..255)."""
    rgba = G.warp(view.rgba, shift_affine(A, view.origin), out_hw)
    a = rgba[..., 3:4].astype(np.uint16)
    img[:] = np.minimum(rgba[..., :3] + (img * (255 - a) + 127) // 255, 255).astype(np.uint8)
    return rgba[..., 3]


def other_view_affine(view, centre: np.ndarray, side_px: float) -> np.ndarray:
    """A placing another object's view so that its box is about side_px wide, centred at `centre` (output px)."""
    b = view.box
    s = side_px / max(b[2] - b[0] + 1.0, b[3] - b[1] + 1.0, 1.0)
    c_src = np.array([(b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0])
    return np.array([[s, 0.0, centre[0] - s * c_src[0]], [0.0, s, centre[1] - s * c_src[1]]])


def _draw_clutter(
    img: np.ndarray,
    rng: np.random.Generator,
    out_hw: tuple[int, int],
    centre: np.ndarray,
    radius: float,
    backdrops: Backdrops,
    others: list | None,
) -> np.ndarray:
    """One distractor or occluder at `centre`: a shape or (half the time, with others) another object's view.
    Returns its mask (bool [h, w])."""
    if others and rng.uniform() < 0.5:
        o = others[int(rng.integers(len(others)))]
        return paste_view(img, o, other_view_affine(o, centre, 2 * radius), out_hw) >= 128
    m = shape_mask(rng, out_hw, centre, radius)
    np.copyto(img, backdrops.fill(rng, out_hw), where=m[..., None])
    return m


# ------------------------------------------------------------------------------------------------ camera


def camera_effects(
    img: np.ndarray, rng: np.random.Generator, cfg: CompositeConfig, backdrops: Backdrops
) -> np.ndarray:
    """Brightness, contrast and tint (one per-channel lookup table), Gaussian blur and noise; a new array."""
    gain = (1.0 + rng.uniform(-cfg.contrast, cfg.contrast)) * (1.0 + rng.uniform(-cfg.tint, cfg.tint, size=3))
    mean = float(img.mean())
    offset = mean * (1.0 - gain) + 255.0 * rng.uniform(-cfg.brightness, cfg.brightness)
    levels = np.arange(256, dtype=np.float64)[:, None]
    lut = np.clip(levels * gain[None, :] + offset[None, :] + 0.5, 0, 255).astype(np.uint8)
    out = cv2.LUT(img, lut.reshape(256, 1, 3))
    if rng.uniform() < cfg.blur_p:
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=float(rng.uniform(*cfg.blur_sigma)))
    if rng.uniform() < cfg.noise_p:
        sigma = float(rng.uniform(*cfg.noise_sigma))
        noisy = out.astype(np.float32) + sigma * backdrops.gaussian(rng, out.shape)
        out = np.clip(noisy + 0.5, 0, 255).astype(np.uint8)
    return out


# ------------------------------------------------------------------------------------------------ composite


def composite(
    view,
    A: np.ndarray,
    out_hw: tuple[int, int],
    rng: np.random.Generator,
    backdrops: Backdrops,
    cfg: CompositeConfig | None = None,
    others: list | None = None,
    background: np.ndarray | None = None,
    effects: bool = True,
) -> Composite:
    """The view composited through A onto a background of out_hw (module doc); labels in output px.

    `background` (uint8 out_hw x 3) replaces the random one; effects=False skips the clutter and the camera
    effects (what the exactness test uses). `others`: pool views of other objects, drawn as distractors and
    occluders in place of half the shapes.
    """
    cfg = cfg or CompositeConfig()
    h, w = out_hw
    if background is not None:
        img = np.array(background, dtype=np.uint8, copy=True)
    else:
        img = np.array(backdrops.background(rng, out_hw, cfg.photo_p), copy=True)
    box = np.concatenate([G.apply_affine(A, view.box[:2]), G.apply_affine(A, view.box[2:])])
    side = max(box[2] - box[0], box[3] - box[1], 2.0)
    centre = np.array([(box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0])

    if effects and rng.uniform() < cfg.distractor_p:
        for _ in range(int(rng.integers(cfg.n_distractors[0], cfg.n_distractors[1] + 1))):
            c = rng.uniform([0.0, 0.0], [w, h])
            _draw_clutter(img, rng, out_hw, c, side * rng.uniform(*cfg.distractor_size), backdrops, others)

    paste_view(img, view, A, out_hw)
    uv = G.apply_affine(A, view.uv)
    vis = np.asarray(view.vis, np.int64).copy()

    occ = None
    if effects and rng.uniform() < cfg.occluder_p:
        occ = np.zeros(out_hw, bool)
        for _ in range(int(rng.integers(cfg.n_occluders[0], cfg.n_occluders[1] + 1))):
            c = centre + rng.uniform(-0.5, 0.5, size=2) * side
            occ |= _draw_clutter(
                img, rng, out_hw, c, side * rng.uniform(*cfg.occluder_size), backdrops, others
            )
        iu = np.clip(np.floor(uv[:, 0] + 0.5).astype(int), 0, w - 1)
        iv = np.clip(np.floor(uv[:, 1] + 0.5).astype(int), 0, h - 1)
        covered = occ[iv, iu] & inside_out(uv, out_hw)
        vis[(vis == Vis.VISIBLE) & covered] = Vis.OCCLUDED

    if effects:
        img = camera_effects(img, rng, cfg, backdrops)
    inside = image_region_mask(A, view.image_size, out_hw)
    if inside is not None:
        img[~inside] = 0  # after the camera effects: a crop's padding beyond the image border is exactly 0
    vis[~inside_out(uv, out_hw)] = Vis.OUTSIDE
    return Composite(image=img, uv=uv, vis=vis, A=np.asarray(A, np.float64), box=box, occluder=occ)
