"""The page's camera: an orbit around the mesh centre, in keyloc's OpenCV convention.

Pose T_cam_model = (R, t), x_cam = R @ x_model + t. The view keeps
- `target`: the orbit centre in the model frame (the mesh's bounding-box centre),
- `R`: the camera rotation,
- `distance`: the camera-frame depth of the target,
- `pan`: the camera-frame (x, y) offset of the target, metres,
so that the target lands at camera point (pan_x, pan_y, distance): t = (pan_x, pan_y, distance) - R @ target.
Orbiting left-multiplies R by a rotation about the camera's own y (yaw) and x (pitch) axes, which turns the
object about its centre whatever the model's up axis is; t follows from the formula above, so the target stays put.
Intrinsics are fixed: K = [[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]] (the image centre is a pixel
centre's coordinate, as in OpenCV).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from keyloc.geometry import rot_x, rot_y
from keyloc.pixels import intrinsics

DEFAULT_WIDTH, DEFAULT_HEIGHT, DEFAULT_F = 640, 480, 600.0
FILL = 0.85  # the initial view fits the bounding sphere in 85 % of the image's smaller side
ZOOM_LIMITS = (0.05, 20.0)  # distance, as a multiple of the initial distance


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """The rotation closest to R (SVD), so that many orbit steps never drift off SO(3)."""
    U, _, Vt = np.linalg.svd(R)
    Q = U @ Vt
    if np.linalg.det(Q) < 0:
        U[:, -1] *= -1
        Q = U @ Vt
    return Q


def look_at(direction: np.ndarray, up: np.ndarray) -> np.ndarray:
    """R of a camera that looks along `direction` (model frame) with the model's `up` pointing up in the image."""
    z = np.asarray(direction, np.float64)
    z = z / np.linalg.norm(z)
    down = -np.asarray(up, np.float64)
    y = down - z * float(down @ z)
    if np.linalg.norm(y) < 1e-9:  # looking straight along up: any perpendicular will do
        y = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)
    return np.vstack([x, y, z])  # rows: camera axes in the model frame


@dataclass
class OrbitView:
    target: np.ndarray
    distance: float
    R: np.ndarray
    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    f: float = DEFAULT_F
    pan: np.ndarray = field(default_factory=lambda: np.zeros(2))
    initial_distance: float = 0.0
    rev: int = 0  # bumped on every change, so that the page can drop stale images

    @classmethod
    def around(
        cls,
        bounds: np.ndarray,
        width: int = DEFAULT_WIDTH,
        height: int = DEFAULT_HEIGHT,
        f: float = DEFAULT_F,
    ) -> OrbitView:
        """The initial view of a mesh with (2, 3) `bounds`: from the front-left, above, model +z up."""
        b = np.asarray(bounds, np.float64)
        target = (b[0] + b[1]) / 2
        radius = max(float(np.linalg.norm(b[1] - b[0]) / 2), 1e-6)
        distance = f * radius / (FILL * min(width, height) / 2) + radius
        R = look_at(np.array([-0.6, 1.0, -0.55]), np.array([0.0, 0.0, 1.0]))
        return cls(target, distance, R, width, height, f, initial_distance=distance)

    @property
    def K(self) -> np.ndarray:
        return intrinsics(self.f, self.f, (self.width - 1) / 2, (self.height - 1) / 2)

    @property
    def t(self) -> np.ndarray:
        return np.array([self.pan[0], self.pan[1], self.distance]) - self.R @ self.target

    def orbit(self, yaw: float, pitch: float) -> None:
        """Turn the object about its centre: yaw about the camera's y axis, then pitch about its x axis (radians)."""
        self.R = orthonormalize(rot_x(pitch) @ rot_y(yaw) @ self.R)
        self.rev += 1

    def orbit_pixels(self, du: float, dv: float, rad_per_px: float = 0.01) -> None:
        """A drag of (du, dv) image pixels: the front surface follows the pointer."""
        self.orbit(-du * rad_per_px, dv * rad_per_px)

    def zoom(self, factor: float) -> None:
        """Multiply the camera distance by `factor` (< 1 is closer), within ZOOM_LIMITS of the initial one."""
        lo, hi = (z * self.initial_distance for z in ZOOM_LIMITS)
        self.distance = float(min(max(self.distance * factor, lo), hi))
        self.rev += 1

    def pan_pixels(self, du: float, dv: float) -> None:
        """Move the target by (du, dv) image pixels at its depth."""
        self.pan = self.pan + np.array([du, dv]) * self.distance / self.f
        self.rev += 1

    def pose_json(self) -> dict:
        return {
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "width": self.width,
            "height": self.height,
        }
