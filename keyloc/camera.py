"""The camera and pixel convention of keyloc, and the one module where lens distortion is handled.

Convention (OpenCV): camera frame x right, y down, z forward; pixel (u, v) = (column, row); integer coordinates
are pixel centres, (0, 0) is the centre of the top-left pixel; u = fx*x/z + s*y/z + cx, v = fy*y/z + cy.
Pose T_cam_model = (R, t): x_cam = R @ x_model + t. Metres.

Renders and every piece of ground truth are distortion-free (pinhole K). Distorted input is handled here only:
- `undistort_image(image, camera)` resamples a distorted photo to the pinhole K (before the network), or
- `undistort_points(uv, camera)` maps distorted pixel coordinates to pinhole-K pixels (before PnP).
Distortion coefficients use OpenCV's order (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]]).

Camera files read by `load_camera(path)`:
- keyloc JSON: `{"K": [[fx, s, cx], [0, fy, cy], [0, 0, 1]], "width": W, "height": H, "dist": [k1, k2, p1, p2, k3]}`
  ("dist" optional, default none). `Camera.to_json()` writes this form.
- BOP: a `scene_camera.json` entry `{"cam_K": [9 row-major], "depth_scale": ...}` (no image size in BOP: pass
  width/height), a whole scene_camera.json (pass `entry=<im_id>`, default the first), or a dataset
  `camera.json` `{"fx", "fy", "cx", "cy", "width", "height"}`.
- ROS `camera_info` YAML (camera_calibration's ost.yaml: image_width, image_height,
  camera_matrix {rows, cols, data}, distortion_coefficients {data}), or a `sensor_msgs/CameraInfo` dump
  (width, height, K or k [9], D or d).
- OpenCV FileStorage (.xml, or YAML starting with `%YAML:1.0`): nodes camera_matrix | cameraMatrix | K,
  distortion_coefficients | dist_coeffs | distCoeffs | D, image_width | width, image_height | height.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from keyloc.pixels import intrinsics


class CameraFileError(ValueError):
    """A camera file that cannot be read or does not hold valid intrinsics."""


@dataclass
class Camera:
    K: np.ndarray  # (3, 3) float64
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))  # OpenCV order; empty or zeros = none

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        self.width, self.height = int(self.width), int(self.height)
        validate_K(self.K)
        if self.width <= 0 or self.height <= 0:
            raise CameraFileError(f"image size must be positive, got {self.width}x{self.height}")
        if self.dist.size not in (0, 4, 5, 8, 12, 14):
            raise CameraFileError(
                f"distortion must have 0, 4, 5, 8, 12 or 14 coefficients, got {self.dist.size}"
            )
        if not np.all(np.isfinite(self.dist)):
            raise CameraFileError("distortion coefficients must be finite")

    @property
    def has_distortion(self) -> bool:
        return bool(self.dist.size and np.any(self.dist != 0))

    def to_json(self) -> dict:
        return {"K": self.K.tolist(), "width": self.width, "height": self.height, "dist": self.dist.tolist()}


def validate_K(K: np.ndarray) -> None:
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise CameraFileError("K must be a finite 3x3 matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CameraFileError("K: fx and fy must be positive")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise CameraFileError("K must be upper triangular with K[2,2] = 1")


# ---------------------------------------------------------------------------------------------- projection


def transform(points_model: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """x_cam = R @ x_model + t for (N, 3) points."""
    return np.asarray(points_model, np.float64) @ np.asarray(R, np.float64).T + np.asarray(
        t, np.float64
    ).reshape(3)


def project(
    points: np.ndarray, K: np.ndarray, R: np.ndarray | None = None, t: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection: uv = (K @ X)[:2] / z, X = R @ x + t (or x itself when R, t are None).

    Returns (uv (N, 2) float64, z (N,) float64 camera depth). Points with z <= 0 get uv = NaN.
    """
    X = np.asarray(points, np.float64).reshape(-1, 3)
    if R is not None:
        X = transform(X, R, np.zeros(3) if t is None else t)
    z = X[:, 2].copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        h = X @ np.asarray(K, np.float64).T
        uv = h[:, :2] / h[:, 2:3]
    uv[z <= 0] = np.nan
    return uv, z


def pixel_rays(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions (N, 3), with z = 1, through pixel coordinates uv: K^-1 @ [u, v, 1]."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    h = np.column_stack([uv, np.ones(len(uv))])
    return np.linalg.solve(np.asarray(K, np.float64), h.T).T


# ---------------------------------------------------------------------------------------------- distortion


def distort_points(uv_pinhole: np.ndarray, camera: Camera) -> np.ndarray:
    """Where a pinhole-K pixel lands in the distorted image (the forward lens model)."""
    rays = pixel_rays(uv_pinhole, camera.K)
    out, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.K, camera.dist)
    return out.reshape(-1, 2)


def undistort_points(uv: np.ndarray, camera: Camera) -> np.ndarray:
    """Distorted pixel coordinates -> pinhole-K pixel coordinates (before PnP), iterated to 1e-12."""
    uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    if not camera.has_distortion:
        return uv.reshape(-1, 2).copy()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x spells the iterated variant separately
        out = cv2.undistortPointsIter(uv, camera.K, camera.dist, None, camera.K, crit)
    else:  # OpenCV 5: undistortPoints takes the criteria
        out = cv2.undistortPoints(uv, camera.K, camera.dist, R=None, P=camera.K, criteria=crit)
    return out.reshape(-1, 2)


def undistort_image(image: np.ndarray, camera: Camera) -> np.ndarray:
    """Resample a distorted image onto the pinhole K of `camera` (bilinear), same size (before the network)."""
    if not camera.has_distortion:
        return image
    map1, map2 = cv2.initUndistortRectifyMap(
        camera.K, camera.dist, None, camera.K, (camera.width, camera.height), cv2.CV_32FC1
    )
    return cv2.remap(image, map1, map2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


# ---------------------------------------------------------------------------------------------- readers


KEYLOC_CAMERA_FIELDS = ("K", "width", "height")  # and "dist", optional
BOP_CAMERA_FIELDS = ("fx", "fy", "cx", "cy", "width", "height")


def _lacks(kind: str, d: dict, fields: tuple[str, ...]) -> None:
    """CameraFileError naming the fields of `fields` that `d` lacks (none: nothing raised)."""
    missing = [f for f in fields if f not in d]
    if missing:
        names = ", ".join(repr(f) for f in missing)
        raise CameraFileError(f"{kind} lacks field{'s' if len(missing) > 1 else ''} {names}")


def camera_from_keyloc_json(d: dict) -> Camera:
    _lacks("keyloc camera JSON", d, KEYLOC_CAMERA_FIELDS)
    return Camera(
        K=np.asarray(d["K"], np.float64), width=d["width"], height=d["height"], dist=d.get("dist") or []
    )


def camera_from_bop_entry(entry: dict, width: int | None, height: int | None) -> Camera:
    if width is None or height is None:
        raise CameraFileError("a BOP scene_camera entry has no image size: pass width and height")
    K = np.asarray(entry["cam_K"], np.float64).reshape(3, 3)
    return Camera(K=K, width=width, height=height)


def camera_from_ros_yaml(d: dict) -> Camera:
    if "camera_matrix" in d:
        K = np.asarray(d["camera_matrix"]["data"], np.float64).reshape(3, 3)
        dist = (d.get("distortion_coefficients") or {}).get("data") or []
        return Camera(K=K, width=d["image_width"], height=d["image_height"], dist=dist)
    k = d.get("K", d.get("k"))
    if k is not None and "width" in d:
        return Camera(
            K=np.asarray(k, np.float64).reshape(3, 3),
            width=d["width"],
            height=d["height"],
            dist=d.get("D", d.get("d")) or [],
        )
    raise CameraFileError("YAML holds neither a ROS camera_info (camera_matrix) nor a CameraInfo (K, width)")


def camera_from_opencv_filestorage(path: str | Path) -> Camera:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise CameraFileError(f"{path}: OpenCV cannot open it as a FileStorage")

    def node(*names):
        for n in names:
            nd = fs.getNode(n)
            if not nd.empty():
                return nd
        return None

    try:
        kn = node("camera_matrix", "cameraMatrix", "K")
        if kn is None:
            raise CameraFileError(f"{path}: no camera_matrix / cameraMatrix / K node")
        K = kn.mat()
        dn = node("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")
        dist = dn.mat().reshape(-1) if dn is not None and dn.mat() is not None else np.zeros(0)
        wn, hn = node("image_width", "width"), node("image_height", "height")
        if wn is None or hn is None:
            raise CameraFileError(f"{path}: no image_width / image_height nodes")
        return Camera(K=K, width=int(wn.real()), height=int(hn.real()), dist=dist)
    finally:
        fs.release()


def load_camera(
    path: str | Path, *, entry: str | int | None = None, width: int | None = None, height: int | None = None
) -> Camera:
    """Read a camera file in any of the formats in the module docstring (detected from its content)."""
    path = Path(path)
    if not path.is_file():
        raise CameraFileError(f"{path}: no such file")
    try:
        return _read_camera(path, entry, width, height)
    except CameraFileError as e:  # every message names the file
        msg = str(e)
        raise CameraFileError(msg if msg.startswith(f"{path}:") else f"{path}: {msg}") from None
    except KeyError as e:
        raise CameraFileError(f"{path}: lacks field {e.args[0]!r}") from None
    except (TypeError, ValueError, AttributeError) as e:
        raise CameraFileError(f"{path}: cannot read camera: {type(e).__name__}: {e}") from None


def _read_camera(path: Path, entry: str | int | None, width: int | None, height: int | None) -> Camera:
    text = path.read_text(errors="replace")
    head = text.lstrip()[:64]
    if path.suffix.lower() == ".xml" or head.startswith("%YAML") or head.startswith("<?xml"):
        return camera_from_opencv_filestorage(path)
    if path.suffix.lower() == ".json" or head.startswith("{"):
        d = json.loads(text)
        if not isinstance(d, dict):
            raise CameraFileError("JSON is not a keyloc, BOP camera or BOP scene_camera file (not an object)")
        if "K" in d:
            return camera_from_keyloc_json(d)
        if "cam_K" in d:
            return camera_from_bop_entry(d, width, height)
        if {"fx", "fy", "cx", "cy"} & set(d):
            _lacks("BOP camera JSON", d, BOP_CAMERA_FIELDS)
            K = intrinsics(d["fx"], d["fy"], d["cx"], d["cy"])
            return Camera(K=K, width=d["width"], height=d["height"])
        if d and all(isinstance(v, dict) and "cam_K" in v for v in d.values()):
            key = str(entry) if entry is not None else next(iter(d))
            if key not in d:
                raise CameraFileError(f"no entry {key!r} in scene_camera.json")
            return camera_from_bop_entry(d[key], width, height)
        if {"width", "height", "dist"} & set(d):  # a keyloc camera without its intrinsics
            _lacks("keyloc camera JSON", d, KEYLOC_CAMERA_FIELDS)
        raise CameraFileError(
            "JSON is not a keyloc, BOP camera or BOP scene_camera file (a keyloc camera has fields "
            "'K', 'width', 'height')"
        )
    import yaml

    return camera_from_ros_yaml(yaml.safe_load(text))
