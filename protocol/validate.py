"""Field validators for op handlers: each names the field it rejects.

Handlers parse `args` and `buffers` into a dataclass through these functions at the boundary, so that
everything inside can trust its types. Every failure raises OpError("bad_request", ..., field=<name>).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import OpError

_MISSING = object()


def _bad(field: str, message: str) -> OpError:
    return OpError("bad_request", f"{field}: {message}", field)


def _value(args: dict, name: str, default: Any) -> Any:
    """args[name], else the default; a field without either is required."""
    v = args.get(name, default)
    if v is _MISSING:
        raise _bad(name, "is required")
    return v


def _check_range(name: str, v: float, lo: float | None, hi: float | None) -> None:
    if lo is not None and v < lo:
        raise _bad(name, f"must be >= {lo}, got {v}")
    if hi is not None and v > hi:
        raise _bad(name, f"must be <= {hi}, got {v}")


def get_str(args: dict, name: str, default: Any = _MISSING, choices: Sequence[str] | None = None) -> str:
    v = _value(args, name, default)
    if not isinstance(v, str):
        raise _bad(name, f"must be a string, got {type(v).__name__}")
    if choices is not None and v not in choices:
        raise _bad(name, f"must be one of {list(choices)}, got {v!r}")
    return v


def get_bool(args: dict, name: str, default: Any = _MISSING) -> bool:
    v = _value(args, name, default)
    if not isinstance(v, bool):
        raise _bad(name, f"must be true or false, got {type(v).__name__}")
    return v


def get_int(
    args: dict, name: str, default: Any = _MISSING, lo: int | None = None, hi: int | None = None
) -> int:
    v = _value(args, name, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _bad(name, f"must be an integer, got {type(v).__name__}")
    _check_range(name, v, lo, hi)
    return v


def get_float(
    args: dict, name: str, default: Any = _MISSING, lo: float | None = None, hi: float | None = None
) -> float:
    v = _value(args, name, default)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _bad(name, f"must be a number, got {type(v).__name__}")
    v = float(v)
    if not math.isfinite(v):
        raise _bad(name, "must be finite")
    _check_range(name, v, lo, hi)
    return v


def get_matrix(args: dict, name: str, shape: tuple[int | None, ...], default: Any = _MISSING) -> np.ndarray:
    """A nested JSON list of numbers as a float64 array of `shape` (None = any length), finite."""
    v = _value(args, name, default)
    if v is None:
        return None  # type: ignore[return-value]
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise _bad(name, "must be a (nested) list of numbers") from None
    _check_shape(name, a, shape)
    if not np.all(np.isfinite(a)):
        raise _bad(name, "must be finite (no NaN or inf)")
    return a


def _check_shape(name: str, a: np.ndarray, shape: tuple[int | None, ...]) -> None:
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise _bad(name, f"must have shape {want}, got {'x'.join(map(str, a.shape)) or 'scalar'}")


def get_array(
    buffers: dict[str, np.ndarray],
    name: str,
    dtypes: Sequence[str],
    shape: tuple[int | None, ...],
    finite: bool = True,
    required: bool = True,
) -> np.ndarray | None:
    """A decoded buffer by name, with its dtype, shape and (for floats) finiteness checked."""
    a = buffers.get(name)
    if a is None:
        if required:
            raise _bad(name, "buffer is required")
        return None
    if a.dtype.name not in dtypes:
        raise _bad(name, f"dtype must be one of {list(dtypes)}, got {a.dtype.name}")
    _check_shape(name, a, shape)
    if finite and a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise _bad(name, "must be finite (no NaN or inf)")
    return a


def get_image(
    buffers: dict[str, np.ndarray], name: str = "image", required: bool = True
) -> np.ndarray | None:
    """An RGB uint8 HxWx3 image buffer (raw or decoded from PNG/JPEG), non-empty."""
    img = get_array(buffers, name, ("uint8",), (None, None, None), required=required)
    if img is None:
        return None
    if img.shape[2] != 3:
        raise _bad(name, f"must have 3 channels (RGB), got {img.shape[2]}")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise _bad(name, "is empty")
    return img


def get_K(args: dict, name: str = "K") -> np.ndarray:
    """A 3x3 pinhole intrinsics matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0."""
    K = get_matrix(args, name, (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise _bad(name, "fx and fy must be positive")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise _bad(name, "must be upper triangular with K[2,2] = 1")
    return K


def get_rotation(args: dict, name: str = "R", tol: float = 1e-6) -> np.ndarray:
    """A 3x3 rotation matrix (row-major nested list), orthonormal with det +1 within `tol`."""
    R = get_matrix(args, name, (3, 3))
    if np.abs(R @ R.T - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        raise _bad(name, "must be a rotation matrix (orthonormal, det +1)")
    return R
