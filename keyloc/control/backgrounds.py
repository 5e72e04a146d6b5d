"""Backgrounds for randomized renders: photos from a folder (random crop, scale, flip) and procedural images.

Photos are grouped by their folder, and sampling picks a folder first and then a photo in it, so that one big
folder (243 grocery shelves in shared/data/backgrounds) does not drown the small ones. Procedural images are
functions of (kind, seed, params, size) only, so a frame's background is re-made from its JSON record.
"""

from __future__ import annotations

import functools
import os

import cv2
import numpy as np

PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def list_photo_groups(background_dir: str) -> tuple[tuple[str, ...], ...]:
    """Photo paths relative to background_dir, grouped by the folder that holds them, sorted (so the same
    folder gives the same groups on every machine). Raises FileNotFoundError when there is no photo."""
    groups: dict[str, list[str]] = {}
    root = os.path.abspath(background_dir)
    if not os.path.isdir(root):
        raise FileNotFoundError(f"background folder {background_dir!r} does not exist")
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(filenames):
            if name.lower().endswith(PHOTO_EXTENSIONS):
                rel_dir = os.path.relpath(dirpath, root)
                groups.setdefault(rel_dir, []).append(os.path.normpath(os.path.join(rel_dir, name)))
    if not groups:
        raise FileNotFoundError(f"no photos ({', '.join(PHOTO_EXTENSIONS)}) under {background_dir!r}")
    return tuple(tuple(groups[k]) for k in sorted(groups))


def photo_size(path: str) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    from PIL import Image

    with Image.open(path) as im:
        return im.size


@functools.lru_cache(maxsize=32)
def _load_photo(path: str) -> np.ndarray:
    im = cv2.imread(path, cv2.IMREAD_COLOR)
    if im is None:
        raise ValueError(f"cannot read background photo {path!r}")
    return np.ascontiguousarray(im[:, :, ::-1])


def photo_crop(path: str, width: int, height: int, scale: float, x0: int, y0: int, flip: bool) -> np.ndarray:
    """The photo resized by `scale` (at least to width x height), the width x height window at (x0, y0),
    mirrored left-right when `flip`. uint8 HxWx3 RGB."""
    im = _load_photo(path)
    ph, pw = im.shape[:2]
    sw, sh = max(width, round(pw * scale)), max(height, round(ph * scale))
    interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
    big = cv2.resize(im, (sw, sh), interpolation=interp)
    x0 = min(max(0, int(x0)), sw - width)
    y0 = min(max(0, int(y0)), sh - height)
    crop = big[y0 : y0 + height, x0 : x0 + width]
    if flip:
        crop = crop[:, ::-1]
    return np.ascontiguousarray(crop)


# ---------------------------------------------------------------------------------------------------------
# procedural backgrounds


def _color(rng: np.random.Generator) -> list[float]:
    return rng.uniform(0.0, 1.0, size=3).tolist()


def sample_procedural_params(kind: str, rng: np.random.Generator) -> dict:
    """The recorded parameters of a procedural background of `kind` (colours in [0, 1], sizes in pixels)."""
    if kind == "solid":
        return {"color": _color(rng)}
    if kind == "gradient":
        return {"color0": _color(rng), "color1": _color(rng), "angle_deg": float(rng.uniform(0.0, 360.0))}
    if kind == "noise":
        return {
            "color0": _color(rng),
            "color1": _color(rng),
            "octaves": int(rng.integers(2, 6)),
            "base_cell_px": float(rng.uniform(16.0, 160.0)),
            "grain": float(rng.uniform(0.0, 0.15)),
        }
    if kind == "texture":
        return {
            "pattern": ["checker", "stripes", "waves", "dots"][int(rng.integers(4))],
            "color0": _color(rng),
            "color1": _color(rng),
            "period_px": float(rng.uniform(6.0, 80.0)),
            "angle_deg": float(rng.uniform(0.0, 180.0)),
        }
    raise ValueError(f"unknown procedural background kind {kind!r}")


def _mix(c0, c1, a: np.ndarray) -> np.ndarray:
    c0 = np.asarray(c0, dtype=np.float32)
    c1 = np.asarray(c1, dtype=np.float32)
    return (1.0 - a)[..., None] * c0 + a[..., None] * c1


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


def _value_noise(
    rng: np.random.Generator, width: int, height: int, octaves: int, base_cell: float
) -> np.ndarray:
    """Fractal value noise in [0, 1]: octaves of smoothly upsampled random grids, halving cell size and
    amplitude each octave."""
    acc = np.zeros((height, width), dtype=np.float32)
    amp, total, cell = 1.0, 0.0, base_cell
    for _ in range(octaves):
        gw = max(2, int(np.ceil(width / cell)) + 1)
        gh = max(2, int(np.ceil(height / cell)) + 1)
        grid = rng.uniform(0.0, 1.0, size=(gh, gw)).astype(np.float32)
        up = cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        acc += amp * up
        total += amp
        amp *= 0.5
        cell = max(2.0, cell / 2.0)
    return np.clip(acc / total, 0.0, 1.0)


def _pattern(params: dict, width: int, height: int) -> np.ndarray:
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    a = np.deg2rad(params["angle_deg"])
    p = params["period_px"]
    u = (xx * np.cos(a) + yy * np.sin(a)) / p
    v = (-xx * np.sin(a) + yy * np.cos(a)) / p
    pat = params["pattern"]
    if pat == "checker":
        return ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)
    if pat == "stripes":
        return (np.floor(u) % 2).astype(np.float32)
    if pat == "waves":
        return (0.5 + 0.25 * np.sin(2 * np.pi * u) + 0.25 * np.sin(2 * np.pi * v * 0.7 + 1.3)).astype(
            np.float32
        )
    if pat == "dots":
        du, dv = u - np.floor(u) - 0.5, v - np.floor(v) - 0.5
        return ((du * du + dv * dv) < 0.09).astype(np.float32)
    raise ValueError(f"unknown texture pattern {pat!r}")


def procedural(kind: str, seed: int, params: dict, width: int, height: int) -> np.ndarray:
    """A procedural background, uint8 HxWx3 RGB, a function of its arguments only."""
    if kind == "solid":
        img = np.broadcast_to(np.asarray(params["color"], dtype=np.float32), (height, width, 3))
        return _to_uint8(np.array(img))
    if kind == "gradient":
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        a = np.deg2rad(params["angle_deg"])
        proj = xx * np.cos(a) + yy * np.sin(a)
        lo, hi = float(proj.min()), float(proj.max())
        return _to_uint8(_mix(params["color0"], params["color1"], (proj - lo) / max(hi - lo, 1e-6)))
    rng = np.random.default_rng(int(seed))
    if kind == "noise":
        n = _value_noise(rng, width, height, int(params["octaves"]), float(params["base_cell_px"]))
        img = _mix(params["color0"], params["color1"], n)
        g = float(params.get("grain", 0.0))
        if g > 0:
            img = img + rng.normal(0.0, g, size=img.shape).astype(np.float32)
        return _to_uint8(img)
    if kind == "texture":
        return _to_uint8(_mix(params["color0"], params["color1"], _pattern(params, width, height)))
    raise ValueError(f"unknown procedural background kind {kind!r}")


def render_background(bg, width: int, height: int, background_dir: str | None) -> np.ndarray:
    """The background image of a BackgroundParams record."""
    if bg.kind == "photo":
        if not background_dir:
            raise ValueError("a photo background needs background_dir")
        return photo_crop(
            os.path.join(background_dir, bg.path), width, height, bg.scale, bg.x0, bg.y0, bg.flip
        )
    return procedural(bg.kind, bg.seed, bg.params, width, height)


def random_texture(seed: int, size: int = 256) -> np.ndarray:
    """A size x size procedural texture (noise or pattern) for distractor primitives, uint8 RGB."""
    rng = np.random.default_rng(int(seed))
    kind = "noise" if rng.uniform() < 0.5 else "texture"
    params = sample_procedural_params(kind, rng)
    return procedural(kind, int(rng.integers(0, 2**31 - 1)), params, size, size)
