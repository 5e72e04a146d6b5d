"""3D keypoints -> 2D pixels with visibility codes (the thesis's WorldToScreenPoint, plus occlusion).

Visibility codes (docs/formats.md scene_kp.json): 0 outside the image, 1 occluded by another object,
2 self-occluded, 3 visible, 4 unknown (no depth to test against).

The depth test. A keypoint x (camera depth z, pixel uv) is *seen* in a depth buffer D when one of the (up to) four
pixel centres around uv, floor/ceil of u and v, holds a surface within `tol` of z: |D(p) - z| <= tol. The four
neighbours make the test independent of where inside a pixel uv falls, and of the silhouette pixel being
background. Then:
- 3 visible: seen in the scene buffers at a pixel whose instance is the keypoint's own object;
- 1 occluded by another object: not visible, but seen in the object's own depth rendered alone (`depth_self`);
  without depth_self: the nearest pixel shows another object in front (D < z - tol);
- 2 self-occluded: otherwise (the object's own surface is in front).
Default tolerance: `depth_tolerance(diameter) = max(1 mm, 1 % of the diameter)`. Rendered depth is exact to
about 1e-7 m (see render.py), so the tolerance only covers the depth change across the distance between uv and
the neighbouring pixel centres (at most 0.71 px) on a surface seen at a grazing angle.
"""

from __future__ import annotations

import numpy as np

from keyloc.camera import project
from keyloc.pixels import Vis, on_image


def depth_tolerance(diameter: float) -> float:
    """The documented depth-test tolerance in metres: max(1 mm, 1 % of the object diameter)."""
    return max(1e-3, 0.01 * float(diameter))


def in_image(uv: np.ndarray, z: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N,) bool: in front of the camera and inside the image, whose pixels span [-0.5, W - 0.5) x [-0.5, H - 0.5)."""
    with np.errstate(invalid="ignore"):
        return (z > 0) & on_image(uv, width, height)


def _neighbours(uv: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) column and row indices of the pixel centres around each uv, clamped to the image."""
    u0, v0 = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    us = np.stack([u0, u0 + 1, u0, u0 + 1], axis=1)
    vs = np.stack([v0, v0, v0 + 1, v0 + 1], axis=1)
    return np.clip(us, 0, width - 1).astype(np.int64), np.clip(vs, 0, height - 1).astype(np.int64)


def visibility(
    uv: np.ndarray,
    z: np.ndarray,
    depth: np.ndarray | None,
    instance: np.ndarray | None,
    obj_index: int,
    tol: float,
    depth_self: np.ndarray | None = None,
) -> np.ndarray:
    """Visibility code (N,) int32 of points at pixels uv (N, 2) with camera depth z (N,), for object `obj_index`
    (its value in `instance`, i.e. position + 1 in the render's object list). See the module docstring."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    z = np.asarray(z, np.float64).reshape(-1)
    n = len(z)
    if depth is None:
        return np.full(n, Vis.UNKNOWN, np.int32)
    height, width = depth.shape
    inside = in_image(uv, z, width, height)
    vis = np.zeros(n, np.int32)
    if not inside.any():
        return vis
    idx = np.nonzero(inside)[0]
    us, vs = _neighbours(uv[idx], width, height)
    zz = z[idx][:, None]
    d = depth[vs, us].astype(np.float64)
    inst = instance[vs, us] if instance is not None else (d > 0).astype(np.int32) * obj_index
    close = (d > 0) & (np.abs(d - zz) <= tol)
    visible = (close & (inst == obj_index)).any(axis=1)
    if depth_self is not None:
        ds = depth_self[vs, us].astype(np.float64)
        seen_alone = ((ds > 0) & (np.abs(ds - zz) <= tol)).any(axis=1)
        occluded = ~visible & seen_alone
    else:
        un, vn = np.clip(np.rint(uv[idx]), 0, [width - 1, height - 1]).astype(np.int64).T
        dn = depth[vn, un].astype(np.float64)
        inst_n = instance[vn, un] if instance is not None else np.full(len(idx), obj_index)
        occluded = ~visible & (inst_n != obj_index) & (inst_n > 0) & (dn < z[idx] - tol)
    vis[idx] = np.where(visible, Vis.VISIBLE, np.where(occluded, Vis.OCCLUDED, Vis.SELF_OCCLUDED))
    return vis


def project_keypoints(
    points_model: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    depth: np.ndarray | None = None,
    instance: np.ndarray | None = None,
    obj_index: int = 1,
    tol: float = 1e-3,
    depth_self: np.ndarray | None = None,
    width: int | None = None,
    height: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Model-frame points -> (uv (N, 2) float64, z (N,) float64, vis (N,) int32).

    With `depth` (and `instance` for several objects), the codes come from the depth test. Without it, points
    inside a width x height image get 4 (unknown) and the others 0.
    """
    uv, z = project(points_model, K, R, t)
    if depth is not None:
        return uv, z, visibility(uv, z, depth, instance, obj_index, tol, depth_self)
    if width is None or height is None:
        raise ValueError("without a depth buffer, pass width and height")
    vis = np.where(in_image(uv, z, width, height), Vis.UNKNOWN, Vis.OUTSIDE).astype(np.int32)
    return uv, z, vis
