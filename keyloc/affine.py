"""2x3 image affines under the pixel-centre rule, and the warp that applies them (numpy and cv2 only).

Pixel-centre rule: integer coordinates are pixel centres, pixel i covers [i - 0.5, i + 0.5]. Every geometric
step from an image to a network input is a 2x3 affine A, uv_in = A @ [u, v, 1], and the image is warped with
cv2.warpAffine, which samples dst(p) = src(A^-1 p) on the same pixel-centre grid; so the image content and the
keypoints move together exactly.

The rules here are the ones the torch training side (nn_server.augment, nn_server.two_stage.composite,
nn_server.two_stage.model) and the torch-free ONNX runtime (clients/onnx_predict.py) share; docs/formats.md
"ONNX export" writes them out for other runtimes.
"""

from __future__ import annotations

import math

import cv2
import numpy as np


def apply_affine(A: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """uv [..., 2] -> A @ [u, v, 1]."""
    uv = np.asarray(uv, dtype=np.float64)
    return uv @ A[:, :2].T + A[:, 2]


def compose(A2: np.ndarray, A1: np.ndarray) -> np.ndarray:
    """The affine A2 after A1: [A2; 0 0 1] @ [A1; 0 0 1], top two rows."""
    M1 = np.vstack([A1, [0.0, 0.0, 1.0]])
    M2 = np.vstack([A2, [0.0, 0.0, 1.0]])
    return (M2 @ M1)[:2]


def invert(A: np.ndarray) -> np.ndarray:
    """A^-1: the top two rows of [A; 0 0 1]^-1."""
    return np.linalg.inv(np.vstack([A, [0.0, 0.0, 1.0]]))[:2]


def crop_to_image(A: np.ndarray, uv: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints uv [K, 2] and covariances cov [K, 2, 2] from the frame A maps onto (a crop) back to the
    image: uv_img = A^-1 [uv, 1], cov_img = D cov D^T with D = (A^-1)[:, :2]."""
    Ainv = invert(A)
    D = Ainv[:, :2]
    return apply_affine(Ainv, uv), np.einsum("ij,kjl,ml->kim", D, cov, D)


def resize_affine(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """The full image resized: u' = (u + 0.5) * sx - 0.5, sx = W'/W (and the same for v), pixel edges onto
    pixel edges: A = [[sx, 0, 0.5 sx - 0.5], [0, sy, 0.5 sy - 0.5]]."""
    sy = dst_hw[0] / src_hw[0]
    sx = dst_hw[1] / src_hw[1]
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5]])


def crop_affine(centre: np.ndarray, size_wh: np.ndarray, dst_hw: tuple[int, int]) -> np.ndarray:
    """The image region [c - size/2, c + size/2] (continuous coordinates) onto the input's pixel edges
    [-0.5, W' - 0.5] x [-0.5, H' - 0.5]: A = [[sx, 0, -ox sx - 0.5], [0, sy, -oy sy - 0.5]] with sx = W'/w,
    sy = H'/h, (ox, oy) = c - size/2."""
    sx = dst_hw[1] / size_wh[0]
    sy = dst_hw[0] / size_wh[1]
    ox = centre[0] - size_wh[0] / 2
    oy = centre[1] - size_wh[1] / 2
    return np.array([[sx, 0.0, -ox * sx - 0.5], [0.0, sy, -oy * sy - 0.5]])


def crop_side(box: np.ndarray, side_scale: float) -> float:
    """Side of the square crop around a box (x_min, y_min, x_max, y_max, pixel centres): side_scale times its
    larger pixel extent, side = side_scale * max(x_max - x_min + 1, y_max - y_min + 1, 2)."""
    return float(side_scale * max(box[2] - box[0] + 1.0, box[3] - box[1] + 1.0, 2.0))


def crop_affine_for_box(
    box: np.ndarray,
    out_hw: tuple[int, int],
    side_scale: float = 1.25,
    rng: np.random.Generator | None = None,
    scale_jitter: tuple[float, float] = (1.0, 1.0),
    shift_jitter: float = 0.0,
) -> np.ndarray:
    """The crop rule (the keypoint stage's input): A from full-image px to the square of side crop_side(box)
    about the box centre c = ((x0 + x1)/2, (y0 + y1)/2), A = crop_affine(c, (side, side), out_hw). With rng
    (training): side times a log-uniform factor in scale_jitter, centre shifted by up to shift_jitter of the
    side in x and y (an imperfect localiser)."""
    box = np.asarray(box, np.float64)
    c = np.array([(box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0])
    side = crop_side(box, side_scale)
    if rng is not None:
        lo, hi = scale_jitter
        if hi > lo:
            side *= math.exp(rng.uniform(math.log(lo), math.log(hi)))
        if shift_jitter > 0:
            c = c + rng.uniform(-shift_jitter, shift_jitter, size=2) * side
    return crop_affine(c, np.array([side, side]), out_hw)


def box_from_centre_size(u: float, v: float, w: float, h: float) -> np.ndarray:
    """The (x_min, y_min, x_max, y_max) pixel-centre box whose pixel extents (x_max - x_min + 1) are w, h:
    (u - (w - 1)/2, v - (h - 1)/2, u + (w - 1)/2, v + (h - 1)/2)."""
    return np.array([u - (w - 1) / 2.0, v - (h - 1) / 2.0, u + (w - 1) / 2.0, v + (h - 1) / 2.0])


def warp(image: np.ndarray, A: np.ndarray, dst_hw: tuple[int, int], border_value: int = 0) -> np.ndarray:
    """Warp image by A onto a dst_hw canvas (bilinear, border_value outside the image). Where A shrinks a
    source axis by s < 0.999 (s = the norm of A's column) the source is first blurred with a Gaussian of 0.6/s
    source px (0.6 output px; the other axis 1e-3), an anti-aliasing filter that keeps a small feature's
    intensity centroid exactly where its keypoint goes (a plain area or bilinear shrink snaps it to the output
    grid, up to 0.5 px off)."""
    sx, sy = np.linalg.norm(A[:, :2], axis=0)  # how much A scales each source axis
    src = image
    if sx < 0.999 or sy < 0.999:
        sig_x = 0.6 / sx if sx < 0.999 else 0.0
        sig_y = 0.6 / sy if sy < 0.999 else 0.0
        src = cv2.GaussianBlur(image, (0, 0), sigmaX=max(sig_x, 1e-3), sigmaY=max(sig_y, 1e-3))
    h, w = dst_hw
    return cv2.warpAffine(
        src,
        A.astype(np.float64),
        (w, h),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(border_value,) * 3,
    )
