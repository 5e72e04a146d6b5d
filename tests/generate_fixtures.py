"""Procedural test meshes for the Generate tests (no shared data needed)."""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

# Asymmetric intrinsics used across the Generate tests: fx != fy, non-integer principal point.
K_ASYM = np.array([[600.0, 0.0, 300.25], [0.0, 580.0, 251.75], [0.0, 0.0, 1.0]])


def rot(axis: str, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def square_plane(half: float = 0.3) -> trimesh.Trimesh:
    """A square in the model z = 0 plane, normal +z, two triangles."""
    v = [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]]
    return trimesh.Trimesh(vertices=v, faces=[[0, 1, 2], [0, 2, 3]], process=False)


def checker_texture(n: int = 128, cells: int = 8, seed: int = 0) -> np.ndarray:
    """A random-coloured checkerboard: strong corners for ORB/SIFT and a texture to check."""
    rng = np.random.default_rng(seed)
    colors = rng.integers(0, 256, size=(cells, cells, 3), dtype=np.uint8)
    idx = np.arange(n) * cells // n
    return colors[idx[:, None], idx[None, :]]


def textured_box(extents=(0.2, 0.15, 0.1), seed: int = 0) -> trimesh.Trimesh:
    """A box whose six faces each map the whole checkerboard texture (unshared vertices, 12 triangles)."""
    box = trimesh.creation.box(extents=extents)
    v = box.vertices[box.faces].reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    # the two triangles of each box face: map each triangle's corners to texture corners by their position
    uv = np.zeros((len(v), 2))
    for fi in range(len(box.faces)):
        n = box.face_normals[fi]
        ax = [i for i in range(3) if abs(n[i]) < 0.5]
        pts = v[3 * fi : 3 * fi + 3][:, ax]
        e = np.asarray(extents)[ax]
        uv[3 * fi : 3 * fi + 3] = pts / e + 0.5
    vis = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(checker_texture(seed=seed)))
    return trimesh.Trimesh(v, f, visual=vis, process=False)


def textured_sphere(radius: float = 0.08, seed: int = 1) -> trimesh.Trimesh:
    """A UV sphere with the checkerboard texture wrapped by longitude/latitude."""
    s = trimesh.creation.uv_sphere(radius=radius, count=[32, 32])
    d = s.vertices / radius
    uv = np.column_stack(
        [(np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi)) % 1.0, np.arccos(np.clip(d[:, 2], -1, 1)) / np.pi]
    )
    vis = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(checker_texture(seed=seed)))
    return trimesh.Trimesh(s.vertices, s.faces, visual=vis, process=False)
