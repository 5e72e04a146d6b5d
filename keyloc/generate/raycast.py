"""Pixel -> first surface hit on a posed mesh, in the model frame (the thesis's Physics.Raycast).

For pixel (u, v), intrinsics K and pose T_cam_model = (R, t), the camera ray in the model frame is
    origin o = -R^T t,  direction d = R^T K^-1 [u, v, 1]^T   (d has camera-frame z = 1),
so the camera depth of a hit at o + s d is s itself.

Embree (embreex, through trimesh.ray.ray_pyembree; about 2 M rays/s) finds the first face hit along each ray.
Embree works in float32, so the hit point is then recomputed in float64 as the exact intersection of the ray with
that face's plane: the point is on the mesh surface to double precision. Without embree, trimesh's pure-numpy
engine is used (about 40 ms per ray on 100k faces) and a warning is issued once.
Both sides of a face are hit (the renderer also draws faces double-sided). `normal` is the face normal of the mesh
(outward for consistently wound meshes), in the model frame.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import trimesh

from keyloc.camera import pixel_rays

_warned = False


@dataclass
class RaycastResult:
    hit: np.ndarray  # (N,) bool
    xyz: np.ndarray  # (N, 3) float64 model frame, metres; NaN on a miss
    normal: np.ndarray  # (N, 3) float64 model-frame face normal; NaN on a miss
    face: np.ndarray  # (N,) int64 face index; -1 on a miss
    z: np.ndarray  # (N,) float64 camera depth of the hit; NaN on a miss


def intersector(mesh: trimesh.Trimesh):
    """The mesh's cached ray engine (embree when available)."""
    global _warned
    if not trimesh.ray.has_embree and not _warned:
        warnings.warn(
            "embree (embreex) is not available: raycasting falls back to trimesh's slow numpy engine "
            "(about 40 ms per ray on 100k faces); pip install embreex",
            RuntimeWarning,
            stacklevel=3,
        )
        _warned = True
    return mesh.ray


def cast_rays(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray) -> RaycastResult:
    """First hits of model-frame rays o + s d (s > 0). z is s, the ray parameter (camera depth if d_z_cam = 1)."""
    origins = np.asarray(origins, np.float64).reshape(-1, 3)
    directions = np.asarray(directions, np.float64).reshape(-1, 3)
    n = len(directions)
    if len(origins) == 1 and n > 1:
        origins = np.broadcast_to(origins, (n, 3))
    face = np.full(n, -1, np.int64)
    if n:
        face = np.asarray(intersector(mesh).intersects_first(origins, directions), np.int64)
    hit = face >= 0
    xyz = np.full((n, 3), np.nan)
    normal = np.full((n, 3), np.nan)
    z = np.full(n, np.nan)
    if hit.any():
        f = face[hit]
        nrm = np.asarray(mesh.face_normals, np.float64)[f]
        p0 = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)[f, 0]]
        o, d = origins[hit], directions[hit]
        # exact ray / face-plane intersection in float64: n . (o + s d - p0) = 0
        denom = np.einsum("ij,ij->i", nrm, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.einsum("ij,ij->i", nrm, p0 - o) / denom
        bad = ~np.isfinite(s) | (s <= 0)
        if bad.any():
            # grazing rays (the face plane contains the ray) keep embree's float32 location
            locs, idx, _ = intersector(mesh).intersects_location(o[bad], d[bad], multiple_hits=False)
            s_bad = np.full(bad.sum(), np.nan)
            s_bad[idx] = np.linalg.norm(locs - o[bad][idx], axis=1) / np.linalg.norm(d[bad][idx], axis=1)
            s[bad] = s_bad
        xyz[hit] = o + s[:, None] * d
        normal[hit] = nrm
        z[hit] = s
    return RaycastResult(hit=hit, xyz=xyz, normal=normal, face=face, z=z)


def camera_rays_model(
    uv: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), directions (N, 3)) in the model frame of the rays through pixels uv (directions: cam z = 1)."""
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    d_cam = pixel_rays(uv, K)
    return -R.T @ t, d_cam @ R  # (R^T d^T)^T = d R


def raycast(
    mesh: trimesh.Trimesh, K: np.ndarray, R: np.ndarray, t: np.ndarray, uv: np.ndarray
) -> RaycastResult:
    """First surface hits of the camera rays through pixels uv (N, 2) for the mesh posed at (R, t)."""
    origin, dirs = camera_rays_model(uv, K, R, t)
    return cast_rays(mesh, origin[None, :], dirs)


def visible_from(
    mesh: trimesh.Trimesh, points: np.ndarray, cam_center_model: np.ndarray, eps: float
) -> np.ndarray:
    """(N,) bool: the first hit of the ray from `cam_center_model` towards each point lies within eps of it."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    c = np.asarray(cam_center_model, np.float64).reshape(3)
    d = points - c
    dist = np.linalg.norm(d, axis=1)
    d = d / dist[:, None]
    res = cast_rays(mesh, c[None, :], d)
    return res.hit & (res.z >= dist - eps)
