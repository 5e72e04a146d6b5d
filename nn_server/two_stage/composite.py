"""Compositing on the training side: a pool view (the object alone, rendered once) onto a new background, with
occluders, distractors and camera effects, straight into the network's input (a crop or the downscaled image).

Plain functions over numpy arrays. The geometry is one 2x3 affine A from full-image pixels to output pixels
(nn_server.augment's pixel-centre rule): the patch goes through A composed with its origin shift, warped with the
anti-aliasing of augment.warp (the function that cuts crops from real images at inference: a Gaussian of 0.6
output px where A shrinks; warp_region applies it on a pyramid level, see there), and the keypoints through A; so
a crop of a composite equals, on the object's silhouette, a render with the crop's camera K' = [A; 0 0 1] K, and
its labels equal that camera's projection (tests/test_composite.py).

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

Cost (bench/composite.py, AMD EPYC, one core): about 1.7 ms per 96x96 keypoint crop with the view's PNG decode
(0.75 ms of it; 0.96 ms from a decoded view), 2.7-4.5 ms before this module drew in boxes. Everything is drawn in its own bounding box (the view,
other views, shapes and their fills: tests/test_composite_regions.py shows the same pixels), shapes are filled
with cv2.copyTo, blurs use a float-kernel cv2.sepFilter2D, and the procedural backgrounds come from a bank
(ProceduralBank) remade one image every 64 draws.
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
    ends_u = ((0 - A[0, 2]) / sx, (w - 1 - A[0, 2]) / sx)  # u and v are monotone: their ends decide
    ends_v = ((0 - A[1, 2]) / sy, (h - 1 - A[1, 2]) / sy)
    if in_pixel_range(np.array(ends_u), W).all() and in_pixel_range(np.array(ends_v), H).all():
        return None
    u = (np.arange(w) - A[0, 2]) / sx
    v = (np.arange(h) - A[1, 2]) / sy
    cu = in_pixel_range(u, W)
    cv_ = in_pixel_range(v, H)
    if cu.all() and cv_.all():
        return None
    return cv_[:, None] & cu[None, :]


# ------------------------------------------------------------------------------------------------ regions
# Everything drawn into a composite (the view, other views, shapes and their fills) touches only a small part of
# the output; it is warped, filled and blended in its bounding box alone. A region is (x0, y0, x1, y1) in output
# pixels, x1 and y1 exclusive. Outside its box a warp of the whole canvas is 0 in every channel, which leaves
# the composite unchanged, so working in the box gives the whole-canvas result.


def _clip_region(x0: float, y0: float, x1: float, y1: float, out_hw: tuple[int, int]):
    """The integer region [floor(x0), ceil(x1)) x [floor(y0), ceil(y1)) clipped to the output; None when empty."""
    h, w = out_hw
    a, b = max(0, math.floor(x0)), max(0, math.floor(y0))
    c, d = min(w, math.ceil(x1)), min(h, math.ceil(y1))
    if c <= a or d <= b:
        return None
    return a, b, c, d


def gaussian_blur(img: np.ndarray, sigma_x: float, sigma_y: float | None = None) -> np.ndarray:
    """cv2.GaussianBlur's filter (its kernel sizes, reflect-101 border) applied with a float kernel by
    cv2.sepFilter2D: 2-3x faster on uint8 here than GaussianBlur's bit-exact fixed-point path, and within 2 grey
    levels of it."""
    sigma_y = sigma_x if sigma_y is None else sigma_y
    kx = _gauss_kernel(sigma_x)
    ky = kx if sigma_y == sigma_x else _gauss_kernel(sigma_y)
    return cv2.sepFilter2D(img, -1, kx, ky, borderType=cv2.BORDER_REFLECT_101)


def _gauss_kernel(sigma: float) -> np.ndarray:
    k = max(1, round(sigma * 6.0 + 1.0) | 1)  # GaussianBlur's size for 8-bit images: cvRound(6 sigma + 1) | 1
    return cv2.getGaussianKernel(k, sigma, cv2.CV_32F)


def warp_region(src: np.ndarray, M: np.ndarray, out_hw: tuple[int, int]):
    """keyloc.affine.warp(src, M, out_hw) of a premultiplied patch, computed on the bounding box of what M maps
    `src` onto (the rest of that warp is 0): (the warped box, its region), or None where nothing lands on the
    output. Cheaper than warp, the same filter (tests/test_composite_regions.py):
    - the anti-aliasing blur (a Gaussian of 0.6 output px where M shrinks) is applied to the part of the
      source the box samples plus the filters' reach, with the patch's surroundings as zeros (what lies around
      the patch in the full image: nothing; warp reflected the patch's edge rows there, which moved a
      silhouette's centroid by up to 0.2 px);
    - where M shrinks 2x or more, the part first goes down L pyramid levels (cv2.pyrDown: a [1 4 6 4 1]/16
      blur, variance 1 px^2, then every other pixel; 2^L <= 1 / scale, so the grid stays finer than the
      output's), and only the rest of the Gaussian's variance is blurred on the 2^L-times smaller image.
      Both filters are symmetric about the pixel centres they map to, so a silhouette's centroid still lands
      where its keypoints go (within 0.05 px of the one-pass filter; pixels within a grey level on average)."""
    sh, sw = src.shape[:2]
    (a, b, c), (d, e, f) = (float(x) for x in M[0]), (float(x) for x in M[1])
    # bilinear sampling reaches the output wherever the source coordinate lies in (-1, sw) x (-1, sh)
    xs = [a * u + b * v + c for u, v in ((-1.0, -1.0), (sw, -1.0), (-1.0, sh), (sw, sh))]
    ys = [d * u + e * v + f for u, v in ((-1.0, -1.0), (sw, -1.0), (-1.0, sh), (sw, sh))]
    reg = _clip_region(min(xs) - 1, min(ys) - 1, max(xs) + 2, max(ys) + 2, out_hw)
    if reg is None:
        return None
    x0, y0, x1, y1 = reg
    sx, sy = math.hypot(a, d), math.hypot(b, e)  # how much M scales each source axis (as keyloc.affine.warp)
    blur = sx < 0.999 or sy < 0.999
    sig_x = 0.6 / sx if sx < 0.999 else 0.0
    sig_y = 0.6 / sy if sy < 0.999 else 0.0
    # pyrDown levels: each halves the grid; stop while the grid stays finer than the output's (2^L <= 1/scale)
    levels = max(0, int(math.log2(1.0 / max(sx, sy)) + 1e-9)) if blur else 0
    k = 1 << levels
    # the source pixels the box samples (inverse map of its corners), plus the filters' reach and 2 px
    det = a * e - b * d
    us, vs = [], []
    for x, y in ((x0 - 0.5, y0 - 0.5), (x1 - 0.5, y0 - 0.5), (x0 - 0.5, y1 - 0.5), (x1 - 0.5, y1 - 0.5)):
        us.append((e * (x - c) - b * (y - f)) / det)
        vs.append((a * (y - f) - d * (x - c)) / det)
    rx = (math.ceil(3.0 * sig_x) + 4 * k + 2) if blur else 2
    ry = (math.ceil(3.0 * sig_y) + 4 * k + 2) if blur else 2
    u0, v0 = math.floor(min(us)) - rx, math.floor(min(vs)) - ry
    u1, v1 = math.ceil(max(us)) + rx + 1, math.ceil(max(vs)) + ry + 1
    if not blur:  # bilinear alone: the warp's constant border is the zero outside the source
        u0, v0, u1, v1 = max(0, u0), max(0, v0), min(sw, u1), min(sh, v1)
    u1, v1 = u0 + k * -(-(u1 - u0) // k), v0 + k * -(-(v1 - v0) // k)  # whole k x k blocks
    ua, va, ub, vb = max(0, u0), max(0, v0), min(sw, u1), min(sh, v1)
    if ub <= ua or vb <= va:
        return None
    part = src[va:vb, ua:ub]
    if (ua, va, ub, vb) != (u0, v0, u1, v1):
        # the filters see what lies around the patch: nothing (premultiplied zeros), as in the full image
        part = cv2.copyMakeBorder(part, va - v0, v1 - vb, ua - u0, u1 - ub, cv2.BORDER_CONSTANT, value=0)
    kx, ox, oy = 1.0, float(u0), float(v0)  # part px (i, j) -> source px (kx i + ox, kx j + oy)
    if levels:
        for _ in range(levels):
            part = cv2.pyrDown(part)  # [1 4 6 4 1]/16 both ways (variance 1 px^2), then every other px
        # the variance the pyramid blurred with, source px^2: 1 + 4 + ... = (4^L - 1) / 3
        pyr_var = (k * k - 1) / 3.0
        sig_x = math.sqrt(max(sig_x * sig_x - pyr_var, 0.0)) / k
        sig_y = math.sqrt(max(sig_y * sig_y - pyr_var, 0.0)) / k
        kx = float(k)  # pyramid px j sits on part px k j
    if blur:
        # the part's margin is wider than the kernel: what the blur reflects at its edges is never sampled
        part = gaussian_blur(part, max(sig_x, 1e-3), max(sig_y, 1e-3))
    # M after (part px -> source px), then shifted to the box
    Mw = np.array([[a * kx, b * kx, a * ox + b * oy + c - x0], [d * kx, e * kx, d * ox + e * oy + f - y0]])
    out = cv2.warpAffine(part, Mw, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(0, 0, 0, 0))  # fmt: skip
    return out, reg


# ------------------------------------------------------------------------------------------------ sources


def procedural_background(rng: np.random.Generator, out_hw: tuple[int, int]) -> np.ndarray:
    """A procedural background made at the output size (solid, gradient, noise or texture)."""
    from keyloc.control.backgrounds import procedural, sample_procedural_params
    from keyloc.control.randomize import PROCEDURAL_KINDS

    kind = PROCEDURAL_KINDS[int(rng.integers(len(PROCEDURAL_KINDS)))]
    params = sample_procedural_params(kind, rng)
    if "base_cell_px" in params:
        params["base_cell_px"] = max(4.0, params["base_cell_px"] * out_hw[1] / 320.0)
    # contiguous: some kinds come back as a strided view, which cv2 would copy on every crop (0.2 ms)
    return np.ascontiguousarray(
        procedural(kind, int(rng.integers(0, 2**31 - 1)), params, out_hw[1], out_hw[0])
    )


def random_crop(
    image: np.ndarray,
    rng: np.random.Generator,
    out_hw: tuple[int, int],
    zoom: float = 3.0,
    region: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
    """A random window of `image` scaled to cover out_hw (1 to `zoom` times the covering scale), maybe
    mirrored. Bilinear without pre-filtering: a background's aliasing is one more kind of clutter. With
    `region` (x0, y0, x1, y1) only that part of the out_hw window is made (the same draws, the same pixels)."""
    h, w = out_hw
    ph, pw = image.shape[:2]
    s = max(w / pw, h / ph) * math.exp(rng.uniform(0.0, math.log(zoom)))
    x0 = rng.uniform(0.0, max(pw * s - w, 0.0))
    y0 = rng.uniform(0.0, max(ph * s - h, 0.0))
    flip = rng.uniform() < 0.5
    sx = -s if flip else s
    ox = (w - 1) + x0 - 0.5 * s + 0.5 if flip else -x0 + 0.5 * s - 0.5
    A = np.array([[sx, 0.0, ox], [0.0, s, -y0 + 0.5 * s - 0.5]])
    if region is not None:
        A[0, 2] -= region[0]
        A[1, 2] -= region[1]
        w, h = region[2] - region[0], region[3] - region[1]
    # the window lies inside the scaled image, so bilinear samples reach at most half a pixel past its edge,
    # where REPLICATE and REFLECT agree (pixel -1 = pixel 0); REPLICATE is 3x faster in cv2's warpAffine
    return cv2.warpAffine(image, A, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


class ProceduralBank:
    """Procedural backgrounds made once at `size` (a bank of n) and then cropped, scaled and mirrored at random;
    one bank image is remade every `refresh_every` draws, so the bank keeps changing. Making a noise image costs
    about 1.7 ms, a crop of a banked one 0.03 ms: every 64 draws (not 8 as before) the remaking costs 0.03 ms
    a draw instead of 0.2, and the kinds, sizes and crops a draw sees are the same (each bank image is made
    as before)."""

    def __init__(self, seed: int = 0, n: int = 256, size: int = 192, refresh_every: int = 64) -> None:
        self.rng = np.random.default_rng(seed)
        self.size = size
        self.refresh_every = refresh_every
        self.images = [procedural_background(self.rng, (size, size)) for _ in range(n)]
        self.draws = 0

    def sample(
        self,
        rng: np.random.Generator,
        out_hw: tuple[int, int],
        region: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray:
        self.draws += 1
        if self.refresh_every and self.draws % self.refresh_every == 0:
            k = int(self.rng.integers(len(self.images)))
            self.images[k] = procedural_background(self.rng, (self.size, self.size))
        return random_crop(self.images[int(rng.integers(len(self.images)))], rng, out_hw, 2.0, region)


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

    def sample(
        self,
        rng: np.random.Generator,
        out_hw: tuple[int, int],
        region: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray:
        """A random crop of a random photo (random_crop)."""
        return random_crop(self.images[int(rng.integers(len(self.images)))], rng, out_hw, 3.0, region)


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

    def fill(
        self,
        rng: np.random.Generator,
        out_hw: tuple[int, int],
        region: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray:
        """What a shape is filled with: a photo patch, a procedural texture or a flat colour (of out_hw, or
        its `region` alone)."""
        r = rng.uniform()
        if self.photos is not None and r < 0.3:
            return self.photos.sample(rng, out_hw, region)
        if r < 0.7:
            return self.procedural.sample(rng, out_hw, region)
        hw = out_hw if region is None else (region[3] - region[1], region[2] - region[0])
        return np.full((*hw, 3), rng.integers(0, 256, size=3).astype(np.uint8), np.uint8)

    def gaussian(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        n = int(np.prod(shape))
        k = int(rng.integers(0, len(self.noise) - n))
        return self.noise[k : k + n].reshape(shape)


# ------------------------------------------------------------------------------------------------ shapes


def shape_region(rng: np.random.Generator, out_hw: tuple[int, int], centre: np.ndarray, radius: float):
    """An ellipse, a random star-shaped polygon or a bar about `centre`, drawn in its bounding box alone:
    (bool mask of the box, its region), or None where it misses the output."""
    kind = int(rng.integers(3))
    cx, cy = float(centre[0]), float(centre[1])
    if kind == 0:
        axes = (max(1, int(radius * rng.uniform(0.5, 1.0))), max(1, int(radius * rng.uniform(0.3, 1.0))))
        angle = float(rng.uniform(0, 180))
        c = (int(round(cx)), int(round(cy)))
        r = max(axes) + 2
        reg = _clip_region(c[0] - r, c[1] - r, c[0] + r + 1, c[1] + r + 1, out_hw)
        if reg is None:
            return None
        m = np.zeros((reg[3] - reg[1], reg[2] - reg[0]), np.uint8)
        cv2.ellipse(m, (c[0] - reg[0], c[1] - reg[1]), axes, angle, 0, 360, 1, -1)
        return m.view(bool), reg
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
    p = np.round(pts).astype(np.int32)
    lo, hi = p.min(axis=0), p.max(axis=0)
    reg = _clip_region(lo[0] - 1, lo[1] - 1, hi[0] + 2, hi[1] + 2, out_hw)
    if reg is None:
        return None
    m = np.zeros((reg[3] - reg[1], reg[2] - reg[0]), np.uint8)
    cv2.fillPoly(m, [p - np.array([reg[0], reg[1]], np.int32)], 1)
    return m.view(bool), reg


def shape_mask(
    rng: np.random.Generator, out_hw: tuple[int, int], centre: np.ndarray, radius: float
) -> np.ndarray:
    """bool [h, w] mask of an ellipse, a random star-shaped polygon or a bar about `centre` (shape_region on
    the whole output)."""
    m = np.zeros(out_hw, bool)
    got = shape_region(rng, out_hw, centre, radius)
    if got is not None:
        sub, (x0, y0, x1, y1) = got
        m[y0:y1, x0:x1] = sub
    return m


def _over(img: np.ndarray, rgba: np.ndarray, reg: tuple[int, int, int, int]) -> None:
    """Premultiplied RGBA `rgba` over img's region, in place: c + img * (1 - alpha), rounded."""
    x0, y0, x1, y1 = reg
    sub = img[y0:y1, x0:x1]
    inv = cv2.cvtColor(cv2.bitwise_not(cv2.extractChannel(rgba, 3)), cv2.COLOR_GRAY2RGB)  # 255 - alpha
    # round(img * (255 - a) / 255) (cv2 rounds to nearest: the same as (img * (255 - a) + 127) // 255, whose
    # ties cannot occur), then + c saturated at 255
    sub[:] = cv2.add(cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB), cv2.multiply(sub, inv, scale=1.0 / 255.0))


def paste_region(img: np.ndarray, rgba: np.ndarray, M: np.ndarray, out_hw: tuple[int, int]):
    """Composite a premultiplied RGBA patch over img through M (patch px -> output px), in place, in the
    box it lands on; returns (its coverage alpha in the box, uint8 0..255, the region) or None."""
    got = warp_region(rgba, M, out_hw)
    if got is None:
        return None
    warped, reg = got
    _over(img, warped, reg)
    return warped[..., 3], reg


def paste_view(img: np.ndarray, view, A: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Composite a pool view (premultiplied RGBA: black outside the silhouette) over img through A, in place;
    returns its coverage alpha (uint8 [h, w], 0..255)."""
    alpha = np.zeros(out_hw, np.uint8)
    got = paste_region(img, view.rgba, shift_affine(A, view.origin), out_hw)
    if got is not None:
        a, (x0, y0, x1, y1) = got
        alpha[y0:y1, x0:x1] = a
    return alpha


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
):
    """One distractor or occluder at `centre`: a shape or (half the time, with others) another object's view.
    Returns (its mask in its box, bool, the region), or None where it misses the output."""
    if others and rng.uniform() < 0.5:
        o = others[int(rng.integers(len(others)))]
        M = shift_affine(other_view_affine(o, centre, 2 * radius), o.origin)
        got = paste_region(img, o.rgba, M, out_hw)
        return None if got is None else (got[0] >= 128, got[1])
    got = shape_region(rng, out_hw, centre, radius)
    if got is None:
        # draw the fill's values all the same (a 1-px fill): the random stream does not depend on where it fell
        backdrops.fill(rng, out_hw, (0, 0, 1, 1))
        return None
    m, reg = got
    x0, y0, x1, y1 = reg
    # in place into img's box (cv2.copyTo writes through the view; 10x faster than np.copyto with where)
    cv2.copyTo(backdrops.fill(rng, out_hw, reg), m.view(np.uint8), img[y0:y1, x0:x1])
    return got


# ------------------------------------------------------------------------------------------------ camera

_LEVELS = np.arange(256, dtype=np.float64).reshape(256, 1, 1)


def camera_effects(
    img: np.ndarray, rng: np.random.Generator, cfg: CompositeConfig, backdrops: Backdrops
) -> np.ndarray:
    """Brightness, contrast and tint (one per-channel lookup table), Gaussian blur and noise; a new array."""
    gain = (1.0 + rng.uniform(-cfg.contrast, cfg.contrast)) * (1.0 + rng.uniform(-cfg.tint, cfg.tint, size=3))
    mean = sum(cv2.mean(img)[:3]) / 3.0  # the mean over all values (cv2.mean: per channel, one pass)
    offset = mean * (1.0 - gain) + 255.0 * rng.uniform(-cfg.brightness, cfg.brightness)
    lut = _LEVELS * gain + (offset + 0.5)  # [256, 1, 3]: level * gain + offset, rounded below
    np.clip(lut, 0, 255, out=lut)
    out = cv2.LUT(img, lut.astype(np.uint8))
    if rng.uniform() < cfg.blur_p:
        out = gaussian_blur(out, float(rng.uniform(*cfg.blur_sigma)))
    if rng.uniform() < cfg.noise_p:
        sigma = float(rng.uniform(*cfg.noise_sigma))
        # out + sigma * N(0, 1), rounded and saturated to uint8 in one cv2 pass
        out = cv2.add(out, backdrops.gaussian(rng, out.shape) * np.float32(sigma), dtype=cv2.CV_8U)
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
        img = backdrops.background(rng, out_hw, cfg.photo_p)  # a new array (random_crop's warp)
    A = np.asarray(A, np.float64)
    box = G.apply_affine(A, np.reshape(view.box, (2, 2))).ravel()  # the box corners through A
    side = max(box[2] - box[0], box[3] - box[1], 2.0)
    centre = np.array([(box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0])

    if effects and rng.uniform() < cfg.distractor_p:
        for _ in range(int(rng.integers(cfg.n_distractors[0], cfg.n_distractors[1] + 1))):
            c = rng.uniform([0.0, 0.0], [w, h])
            _draw_clutter(img, rng, out_hw, c, side * rng.uniform(*cfg.distractor_size), backdrops, others)

    paste_region(img, view.rgba, shift_affine(A, view.origin), out_hw)
    uv = G.apply_affine(A, view.uv)
    vis = np.asarray(view.vis, np.int64).copy()

    occ = None
    if effects and rng.uniform() < cfg.occluder_p:
        occ = np.zeros(out_hw, bool)
        for _ in range(int(rng.integers(cfg.n_occluders[0], cfg.n_occluders[1] + 1))):
            c = centre + rng.uniform(-0.5, 0.5, size=2) * side
            got = _draw_clutter(
                img, rng, out_hw, c, side * rng.uniform(*cfg.occluder_size), backdrops, others
            )
            if got is not None:
                m, (x0, y0, x1, y1) = got
                occ[y0:y1, x0:x1] |= m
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
