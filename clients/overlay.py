"""Overlays for judging a pose by eye: the reprojected mesh outline (the thesis's Fig. 6.3), the detected
keypoints and their uncertainty ellipses (PK-ROKED Fig. 1), and a contact sheet of several overlays.

Images are uint8 HxWx3 RGB and are never modified in place. Pixel convention: integer (u, v) are pixel centres,
which is also what OpenCV's drawing functions use; sub-pixel positions are drawn with `shift` fixed-point bits.

The outline is the silhouette contour of the projected mesh: every face with all three vertices in front of the
camera is projected (distortion included) and filled into a mask (cv2.fillConvexPoly per face), and cv2.findContours traces
the mask's outer boundary. That is the outline a renderer's mask would give, without a renderer, up to OpenCV's
rasteriser: it also fills the pixels that the edges pass through, so the mask is up to about half a pixel wider
than the pixel-centre rule (measured: 79 extra pixels on a 1940 px² box silhouette of 172 px perimeter, none
missing). Fine for drawing; the scoring library has its own exact IoU.

An uncertainty ellipse at `sigma` is the set {x : (x − uv)ᵀΣ⁻¹(x − uv) = sigma²}: semi-axes sigma·√λ₁,₂ along the
eigenvectors of Σ. For a 2-D Gaussian it holds 1 − exp(−sigma²/2) of the mass: 39.3 % at 1, 86.5 % at 2,
98.9 % at 3 (not the 1-D 68/95/99.7 %). The default sigma is 2.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

SHIFT = 4  # fixed-point bits for sub-pixel drawing
_SCALE = 1 << SHIFT
DEFAULT_SIGMA = 2.0
Array = np.ndarray  # annotation shorthands
Size = tuple[int, int]  # an image size (W, H) in px

GREEN = (0, 255, 0)
RED = (255, 40, 40)
YELLOW = (255, 220, 0)
CYAN = (0, 220, 255)
# Captions: white glyphs on an opaque near-black box (contrast ratio about 18:1), readable over any photo. An
# outline around the glyphs instead (3 px of black under 1 px of white) swamps the strokes at small sizes.
CAPTION_TEXT = (255, 255, 255)
CAPTION_BOX = (20, 20, 20)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _fixed(pts: Array) -> Array:
    return np.round(np.asarray(pts, dtype=np.float64) * _SCALE).astype(np.int32)


def project_points(
    xyz: Array, R: Array, t: Array, K: Array, dist: Array | None = None
) -> tuple[Array, Array]:
    """Pixel positions [N,2] of model points under T_cam_model = (R, t), and their camera depth z [N]."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    z = xyz @ R[2] + t[2]
    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    uv, _ = cv2.projectPoints(
        xyz.reshape(-1, 1, 3),
        rvec,
        np.asarray(t, np.float64).reshape(3, 1),
        K,
        None if dist is None else dist,
    )
    return uv.reshape(-1, 2), z


def silhouette_mask(
    vertices: Array, faces: Array, R: Array, t: Array, K: Array, image_size: Size, dist: Array | None = None
) -> Array:
    """uint8 HxW mask (255 inside) of the projected mesh: faces filled one by one. image_size = (W, H)."""
    w, h = image_size
    uv, z = project_points(vertices, R, t, K, dist)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    front = np.all(z[faces] > 1e-6, axis=1)
    tri = uv[faces[front]]  # [F, 3, 2]
    # Keep triangles that touch the image (with a margin, so fixed-point coordinates cannot overflow).
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    keep = (hi[:, 0] >= -1) & (hi[:, 1] >= -1) & (lo[:, 0] <= w) & (lo[:, 1] <= h)
    tri = np.clip(tri[keep], -4 * max(w, h), 5 * max(w, h))
    mask = np.zeros((h, w), np.uint8)
    # One fillConvexPoly per triangle: fillPoly with many polygons fills their even-odd combination, so the
    # overlapping front and back faces of a closed mesh would cancel out.
    for tri_fixed in _fixed(tri):
        cv2.fillConvexPoly(mask, tri_fixed, 255, cv2.LINE_8, SHIFT)
    return mask


def mesh_outline(
    vertices: Array, faces: Array, R: Array, t: Array, K: Array, image_size: Size, dist: Array | None = None
) -> list[Array]:
    """Outer silhouette contours of the projected mesh, each an int [M, 2] array of (u, v) pixel centres."""
    mask = silhouette_mask(vertices, faces, R, t, K, image_size, dist)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return [c.reshape(-1, 2) for c in contours]


def ellipse_axes(cov: Array, sigma: float = DEFAULT_SIGMA) -> tuple[float, float, float]:
    """(major, minor, angle_deg): semi-axes sigma·√λ of a 2x2 covariance (px²) and the major axis's angle from
    the u axis towards v, in degrees."""
    w, V = np.linalg.eigh(np.asarray(cov, dtype=np.float64))
    w = np.clip(w, 0.0, None)
    major, minor = sigma * np.sqrt(w[1]), sigma * np.sqrt(w[0])
    angle = float(np.degrees(np.arctan2(V[1, 1], V[0, 1])))
    return float(major), float(minor), angle


def draw_outline(image: Array, contours: Sequence[Array], color=GREEN, thickness: int = 2) -> Array:
    out = np.ascontiguousarray(image).copy()
    if len(contours):
        cv2.polylines(out, [c.reshape(-1, 1, 2).astype(np.int32) for c in contours], True, color, thickness)
    return out


def draw_keypoints(
    image: Array,
    uv: Array,
    color=RED,
    radius: float = 3.0,
    labels: Sequence[str] | None = None,
    cov: Array | None = None,
    sigma: float = DEFAULT_SIGMA,
    ellipse_color=YELLOW,
) -> Array:
    """Keypoints as filled dots (and labels), each with its `sigma` uncertainty ellipse when cov is given."""
    out = np.ascontiguousarray(image).copy()
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    for i, p in enumerate(uv):
        if not np.all(np.isfinite(p)):
            continue
        c = tuple(int(v) for v in _fixed(p))
        if cov is not None:
            major, minor, angle = ellipse_axes(cov[i], sigma)
            axes = (max(1, int(round(major * _SCALE))), max(1, int(round(minor * _SCALE))))
            cv2.ellipse(out, c, axes, angle, 0, 360, ellipse_color, 1, cv2.LINE_AA, SHIFT)
        cv2.circle(out, c, int(round(radius * _SCALE)), color, -1, cv2.LINE_AA, SHIFT)
        if labels is not None:
            org = (int(p[0] + radius + 2), int(p[1] - radius - 2))
            cv2.putText(out, str(labels[i]), org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1, cv2.LINE_AA)
    return out


def draw_pose_overlay(
    image: Array,
    K: Array,
    R: Array | None = None,
    t: Array | None = None,
    mesh: tuple[Array, Array] | None = None,
    uv: Array | None = None,
    cov: Array | None = None,
    sigma: float = DEFAULT_SIGMA,
    dist: Array | None = None,
    gt_pose: tuple[Array, Array] | None = None,
    labels: Sequence[str] | None = None,
    title: str | None = None,
) -> Array:
    """The full overlay: ground-truth outline (cyan, if given), estimated outline (green), keypoints (red) with
    their sigma ellipses (yellow), and a title line. mesh = (vertices [V,3] in model units of the pose, faces)."""
    h, w = image.shape[:2]
    out = np.ascontiguousarray(image).copy()
    lw = max(1, int(round(w / 320)))  # 2 px on a 640 px photo, still visible in a half-size contact sheet
    if mesh is not None and gt_pose is not None:
        gt_outline = mesh_outline(mesh[0], mesh[1], gt_pose[0], gt_pose[1], K, (w, h), dist)
        out = draw_outline(out, gt_outline, CYAN, lw)
    if mesh is not None and R is not None and t is not None:
        out = draw_outline(out, mesh_outline(mesh[0], mesh[1], R, t, K, (w, h), dist), GREEN, lw)
    if uv is not None:
        out = draw_keypoints(out, uv, RED, 3.0, labels, cov, sigma)
    if title:
        fs = 0.45 * float(np.clip(w / 640.0, 0.5, 2.0))  # readable on small renders and large photos alike
        draw_caption(out, title, (0, 0), fs)
    return out


def draw_caption(
    image: Array, text: str, corner: tuple[int, int], scale: float, anchor: str = "top"
) -> tuple[int, int, int, int]:
    """Draw `text` in place on a filled CAPTION_BOX box whose top-left (anchor "top") or bottom-left ("bottom")
    corner is `corner` = (x, y); returns the box (x0, y0, x1, y1), clipped to the image."""
    thickness = max(1, int(round(scale * 2.2)))  # 1 px up to scale 0.68, then bolder for big photos
    (tw, th), baseline = cv2.getTextSize(text, _FONT, scale, thickness)
    pad = max(2, int(round(6 * scale)))
    bw, bh = tw + 2 * pad, th + baseline + 2 * pad
    x0 = corner[0]
    y0 = corner[1] if anchor == "top" else corner[1] - bh
    h, w = image.shape[:2]
    box = (max(0, x0), max(0, y0), min(w, x0 + bw), min(h, y0 + bh))
    image[box[1] : box[3], box[0] : box[2]] = CAPTION_BOX
    cv2.putText(image, text, (x0 + pad, y0 + pad + th), _FONT, scale, CAPTION_TEXT, thickness, cv2.LINE_AA)
    return box


def contact_sheet(
    images: Sequence[Array],
    cols: int = 4,
    tile_width: int = 320,
    labels: Sequence[str] | None = None,
    pad: int = 4,
    background: tuple[int, int, int] = (32, 32, 32),
) -> Array:
    """Images resized to tile_width (aspect kept, tiles as tall as the tallest) in a grid of `cols` columns."""
    if not images:
        raise ValueError("contact_sheet needs at least one image")
    tiles = []
    for im in images:
        s = tile_width / im.shape[1]
        tiles.append(
            cv2.resize(im, (tile_width, max(1, int(round(im.shape[0] * s)))), interpolation=cv2.INTER_AREA)
        )
    th = max(t.shape[0] for t in tiles)
    cols = max(1, min(cols, len(tiles)))
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.empty((rows * (th + pad) + pad, cols * (tile_width + pad) + pad, 3), np.uint8)
    sheet[:] = background
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        y, x = pad + r * (th + pad), pad + c * (tile_width + pad)
        sheet[y : y + tile.shape[0], x : x + tile_width] = tile
        if labels is not None:
            draw_caption(sheet, str(labels[i]), (x, y + th), 0.4, anchor="bottom")
    return sheet
