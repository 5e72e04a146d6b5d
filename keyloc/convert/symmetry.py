"""Object symmetries from a BOP `models_info.json`, discretised as bop_toolkit does.

A symmetry transformation (R_s, t_s) maps the model onto itself: the posed model (R·R_s, R·t_s + t) looks the
same as (R, t). BOP stores them per object in `models_info.json`, in millimetres:
- `symmetries_discrete`: a list of 4x4 row-major matrices (16 numbers, translation in mm);
- `symmetries_continuous`: a list of `{"axis": [x, y, z], "offset": [x, y, z] (mm)}`, a rotation of any angle
  about the axis through `offset`.

`symmetry_transformations` reproduces `bop_toolkit_lib.misc.get_symmetry_transformations` exactly (same order,
same discretisation), except that translations come out in metres (keyloc's unit): multiply by `unit_to_m`
(0.001 for BOP's mm). The identity is always the first element.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

MAX_SYM_DISC_STEP = 0.01  # bop_toolkit's default, used by the BOP'19 evaluation


def rotation_about_axis(angle_rad: float, axis: np.ndarray) -> np.ndarray:
    """Rotation matrix for `angle_rad` about `axis` (normalised here), right-handed.

    Rodrigues: R = cos(a)·I + sin(a)·[u]x + (1 − cos(a))·u uᵀ, as in bop_toolkit's transform.rotation_matrix.
    """
    u = np.asarray(axis, dtype=np.float64).reshape(3)
    u = u / np.linalg.norm(u)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    ux = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return c * np.eye(3) + s * ux + (1.0 - c) * np.outer(u, u)


def symmetry_transformations(
    model_info: dict, max_sym_disc_step: float = MAX_SYM_DISC_STEP, unit_to_m: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """All symmetry transformations of one object: (R_syms [S,3,3], t_syms [S,3] in metres).

    Discrete set D = {identity} ∪ symmetries_discrete. Each continuous symmetry is discretised into
    n = ceil(π / max_sym_disc_step) rotations R_i = rot(i·2π/n, axis), t_i = offset − R_i·offset, i = 0..n−1
    (so the vertex furthest from the axis moves at most max_sym_disc_step·diameter between steps).
    With continuous symmetries the result is {(R_c·R_d, R_c·t_d + t_c) for d in D for c in C}, else D.
    `unit_to_m` converts models_info lengths to metres (BOP files are in mm: 0.001).
    """
    trans_disc: list[tuple[np.ndarray, np.ndarray]] = [(np.eye(3), np.zeros(3))]
    for sym in model_info.get("symmetries_discrete", []):
        m = np.asarray(sym, dtype=np.float64).reshape(4, 4)
        trans_disc.append((m[:3, :3].copy(), m[:3, 3] * unit_to_m))

    trans_cont: list[tuple[np.ndarray, np.ndarray]] = []
    for sym in model_info.get("symmetries_continuous", []):
        axis = np.asarray(sym["axis"], dtype=np.float64)
        offset = np.asarray(sym["offset"], dtype=np.float64).reshape(3) * unit_to_m
        n_steps = int(np.ceil(np.pi / max_sym_disc_step))
        step = 2.0 * np.pi / n_steps
        for i in range(n_steps):
            R = rotation_about_axis(i * step, axis)
            trans_cont.append((R, -R @ offset + offset))

    out: list[tuple[np.ndarray, np.ndarray]] = []
    for R_d, t_d in trans_disc:
        if trans_cont:
            for R_c, t_c in trans_cont:
                out.append((R_c @ R_d, R_c @ t_d + t_c))
        else:
            out.append((R_d, t_d))
    return np.stack([r for r, _ in out]), np.stack([t for _, t in out])


def identity_only() -> tuple[np.ndarray, np.ndarray]:
    """The trivial symmetry set of an asymmetric object: just the identity."""
    return np.eye(3)[None], np.zeros((1, 3))


def has_symmetries(model_info: dict) -> bool:
    """True if models_info lists any discrete or continuous symmetry (BOP's 'symmetric object')."""
    return bool(model_info.get("symmetries_discrete")) or bool(model_info.get("symmetries_continuous"))


def load_models_info(path: str | Path) -> dict[int, dict]:
    """models_info.json with integer object ids as keys (lengths stay in the file's unit, mm for BOP)."""
    with open(path) as f:
        raw = json.load(f)
    return {int(k): v for k, v in raw.items()}
