"""keyloc's pixel, visibility and unit conventions, each written once (docs/formats.md, section 1).

- Pixels follow OpenCV: (u, v) = (column, row), integer coordinates at pixel centres, so pixel (i, j) covers
  [i - 0.5, i + 0.5) x [j - 0.5, j + 0.5) and a W x H image covers [-0.5, W - 0.5) x [-0.5, H - 0.5): `on_image`.
- Intrinsics K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in those pixels: `intrinsics`; resizing an image by
  (sx, sy) maps pixel edges onto pixel edges, so u' = (u + 0.5) sx - 0.5: `rescale_intrinsics`.
- Keypoint visibility codes (scene_kp.json, pool views, training labels): `Vis`.
- Lengths are metres inside keyloc and on the wire; BOP files are millimetres: `MM_PER_M`, used only by the
  readers and writers of keyloc/formats/ (and the scorers that read BOP results).
- Config dataclasses are read from JSON strictly (an unknown field is an error naming it): `strict_dataclass`.

tests/test_conventions.py fails when one of these rules is written a second time elsewhere.
"""

from __future__ import annotations

import dataclasses
from enum import IntEnum

import numpy as np

MM_PER_M = 1000.0


class Vis(IntEnum):
    """Keypoint visibility codes (docs/formats.md scene_kp.json)."""

    OUTSIDE = 0  # projects outside the image (or behind the camera)
    OCCLUDED = 1  # hidden by another object
    SELF_OCCLUDED = 2  # hidden by the object itself
    VISIBLE = 3
    UNKNOWN = 4  # no visibility information (e.g. a dataset without masks)


VIS_NAMES = {int(v): v.name.lower().replace("_", "-") for v in Vis}


def in_pixel_range(x: np.ndarray, n: int, margin_px: float = 0.0) -> np.ndarray:
    """Whether pixel-centre coordinates x lie within n pixels along one axis: -0.5 - margin <= x < n - 0.5 +
    margin. NaN is outside."""
    x = np.asarray(x, dtype=np.float64)
    return (x >= -0.5 - margin_px) & (x < n - 0.5 + margin_px)


def on_image(uv: np.ndarray, width: int, height: int, margin_px: float = 0.0) -> np.ndarray:
    """Whether pixel-centre coordinates uv [..., 2] lie on a width x height image (module doc): u within
    `width` pixels and v within `height` (in_pixel_range). NaN is off the image."""
    uv = np.asarray(uv, dtype=np.float64)
    return in_pixel_range(uv[..., 0], width, margin_px) & in_pixel_range(uv[..., 1], height, margin_px)


def intrinsics(fx: float, fy: float, cx: float, cy: float, skew: float = 0.0) -> np.ndarray:
    """K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (float64)."""
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def rescale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of the image resized by (sx, sy): fx' = fx sx, s' = s sx, cx' = (cx + 0.5) sx - 0.5 (and y)."""
    K = np.asarray(K, dtype=np.float64)
    return intrinsics(
        K[0, 0] * sx, K[1, 1] * sy, (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5, K[0, 1] * sx
    )


def _tuples(v: object) -> object:
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def strict_dataclass(cls: type, d: dict | None, what: str | None = None):
    """cls(**d) for a JSON object d (None: the defaults), lists turned into (nested) tuples; ValueError naming
    the unknown fields ("unknown <what> fields [...]", what defaulting to the class name)."""
    d = dict(d or {})
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"unknown {what or cls.__name__} fields {sorted(unknown)}")
    return cls(**{k: _tuples(v) for k, v in d.items()})
