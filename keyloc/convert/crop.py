"""Where to cut the keypoint network's crop: a box from a pose (the prior, or a coarse pose of the localiser) or
from a point set. Never from the target's ground truth at inference.

A box is (x0, y0, x1, y1) in image pixels (pixel centres at integers, OpenCV). nn_server's crop mode pads it by
`crop_pad` and grows it to the input aspect (nn_server.augment.square_box), so a box that scales with the
object's apparent size gives a fixed-scale crop: the object covers the same fraction of the input at any
distance.

The pose box is the box of the projected bounding sphere (centre c, radius r in the model frame):
    c_cam = R c + t,  (u, v) = π(K c_cam),  ρ = r · max(fx, fy) / z_c,
    box = (u − ρ, v − ρ, u + ρ, v + ρ).
ρ is the sphere's apparent radius at the centre's depth (it ignores the small perspective growth of an
off-axis sphere, which is below 1 % at LM-O's 0.5–1.2 m and 100–260 mm objects).
"""

from __future__ import annotations

import numpy as np


def bounding_sphere(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre [3], radius) of the sphere about the axis-aligned box centre holding every vertex (metres),
    the same sphere as keyloc.control.randomize.for_mesh."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    c = 0.5 * (v.min(axis=0) + v.max(axis=0))
    return c, float(np.linalg.norm(v - c, axis=1).max())


def box_corners(vertices: np.ndarray) -> np.ndarray:
    """[8, 3] corners of the model's axis-aligned box (model frame), x fastest: (x0|x1, y0|y1, z0|z1)."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    lo, hi = v.min(axis=0), v.max(axis=0)
    return np.array(
        [[(lo, hi)[i & 1][0], (lo, hi)[(i >> 1) & 1][1], (lo, hi)[(i >> 2) & 1][2]] for i in range(8)]
    )


def box_from_pose(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, centre_m: np.ndarray, radius_m: float
) -> np.ndarray | None:
    """Box (x0, y0, x1, y1) of the sphere (centre_m, radius_m) posed at (R, t) (formula in the module doc);
    None when the centre is not in front of the camera."""
    K = np.asarray(K, np.float64)
    c = np.asarray(R, np.float64) @ np.asarray(centre_m, np.float64) + np.asarray(t, np.float64).reshape(3)
    if not c[2] > 1e-9:
        return None
    u = K[0, 0] * c[0] / c[2] + K[0, 2]
    v = K[1, 1] * c[1] / c[2] + K[1, 2]
    rho = float(radius_m) * max(K[0, 0], K[1, 1]) / c[2]
    return np.array([u - rho, v - rho, u + rho, v + rho])


def box_from_points(uv: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray | None:
    """Box (x0, y0, x1, y1) of the valid points; None when none is valid or finite."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    ok = np.isfinite(uv).all(axis=1)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    if not ok.any():
        return None
    p = uv[ok]
    return np.array([p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()])


def box_from_centre(uv_centre: np.ndarray, radius_px: float) -> np.ndarray:
    """The square box of half-size radius_px about a pixel."""
    u, v = np.asarray(uv_centre, np.float64).reshape(2)
    r = float(radius_px)
    return np.array([u - r, v - r, u + r, v + r])


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (x0, y0, x1, y1) boxes (continuous areas)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / ua) if ua > 0 else 0.0


def centre_distance_ratio(box: np.ndarray, ref: np.ndarray) -> float:
    """Distance between the two boxes' centres over the reference box's half-diagonal (0: same centre)."""
    box, ref = np.asarray(box, np.float64), np.asarray(ref, np.float64)
    d = np.hypot(0.5 * (box[0] + box[2] - ref[0] - ref[2]), 0.5 * (box[1] + box[3] - ref[1] - ref[3]))
    return float(d / (0.5 * np.hypot(ref[2] - ref[0], ref[3] - ref[1])))


def box_from_hull(hull_m: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray | None:
    """The amodal box (x_min, y_min, x_max, y_max) of an object at pose (R, t): the box of its convex hull's
    projected vertices (a silhouette's extremes in u and v lie at hull vertices, since u and v are
    linear-fractional in the point); None when a vertex is behind the camera. The two-stage refine pass crops here."""
    X = np.asarray(hull_m, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(3)
    if not np.all(X[:, 2] > 1e-6):
        return None
    uv = X @ np.asarray(K, np.float64).T
    uv = uv[:, :2] / uv[:, 2:3]
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
