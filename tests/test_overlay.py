"""Overlays: silhouette outline of a projected mesh, uncertainty ellipses, contact sheet."""

from __future__ import annotations

import numpy as np
import shapely.geometry
import shapely.ops
import trimesh

from clients.overlay import (
    contact_sheet,
    draw_keypoints,
    draw_pose_overlay,
    ellipse_axes,
    mesh_outline,
    silhouette_mask,
)
from keyloc.convert.refine import so3_exp

K = np.array([[300.0, 0.0, 80.0], [0.0, 300.0, 60.0], [0.0, 0.0, 1.0]])


def _inside_any_triangle(tri: np.ndarray, w: int, h: int) -> np.ndarray:
    """Pixel-centre point-in-triangle test (barycentric signs), independent of OpenCV's rasteriser."""
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    p = np.stack([u.ravel(), v.ravel()], 1)
    inside = np.zeros(len(p), bool)
    for a, b, c in tri:
        d1 = (b[0] - a[0]) * (p[:, 1] - a[1]) - (b[1] - a[1]) * (p[:, 0] - a[0])
        d2 = (c[0] - b[0]) * (p[:, 1] - b[1]) - (c[1] - b[1]) * (p[:, 0] - b[0])
        d3 = (a[0] - c[0]) * (p[:, 1] - c[1]) - (a[1] - c[1]) * (p[:, 0] - c[0])
        inside |= ((d1 >= 0) & (d2 >= 0) & (d3 >= 0)) | ((d1 <= 0) & (d2 <= 0) & (d3 <= 0))
    return inside.reshape(h, w)


def test_a_square_facing_the_camera_fills_its_projected_square():
    # 10 cm square at 0.5 m, f = 300: 60 px wide, centred on (80, 60) -> pixel centres 50..110 x 30..90
    v = np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    mask = silhouette_mask(v, f, np.eye(3), np.array([0, 0, 0.5]), K, (160, 120))
    rows, cols = np.nonzero(mask)
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (50, 110, 30, 90)
    (outline,) = mesh_outline(v, f, np.eye(3), np.array([0, 0, 0.5]), K, (160, 120))
    assert outline[:, 0].min() == 50 and outline[:, 0].max() == 110


def test_silhouette_of_a_posed_box_covers_the_pixel_centre_rule_plus_at_most_half_a_pixel():
    box = trimesh.creation.box(extents=(0.08, 0.05, 0.03))
    R, t = so3_exp(np.array([0.4, -0.7, 0.3])), np.array([0.01, -0.005, 0.45])
    mask = silhouette_mask(box.vertices, box.faces, R, t, K, (160, 120)) > 0
    uv = (box.vertices @ R.T + t) @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    ref = _inside_any_triangle(uv[box.faces], 160, 120)
    outline = shapely.ops.unary_union([shapely.geometry.Polygon(f) for f in uv[box.faces]])
    assert abs(ref.sum() - outline.area) < 0.05 * outline.area  # the independent rule is right
    assert not (ref & ~mask).any()  # nothing inside is missed
    # OpenCV also fills the pixels its edges pass through: a band of at most ~half a pixel (measured 79 px
    # on a 1940 px^2 silhouette with a 172 px perimeter)
    assert (mask & ~ref).sum() <= 0.6 * outline.length


def test_faces_behind_the_camera_are_not_drawn():
    v = np.array([[-0.05, -0.05, -1.0], [0.05, -0.05, -1.0], [0.0, 0.05, -1.0]])
    assert silhouette_mask(v, np.array([[0, 1, 2]]), np.eye(3), np.zeros(3), K, (160, 120)).max() == 0


def test_ellipse_axes_are_sigma_times_the_root_eigenvalues():
    a = np.radians(30.0)
    Rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    cov = Rot @ np.diag([16.0, 4.0]) @ Rot.T
    major, minor, angle = ellipse_axes(cov, sigma=2.0)
    assert np.isclose(major, 8.0) and np.isclose(minor, 4.0)
    assert np.isclose(angle % 180.0, 30.0)


def test_the_drawn_ellipse_reaches_its_semi_major_axis():
    img = np.zeros((120, 160, 3), np.uint8)
    cov = np.array([[[25.0, 0.0], [0.0, 4.0]]])  # sigma 2 -> semi-axes 10 px along u, 4 px along v
    out = draw_keypoints(img, np.array([[80.0, 60.0]]), cov=cov, sigma=2.0, radius=1.0)
    # the ellipse is yellow (G high, B 0, anti-aliased); the red dot has G = 40
    ys, xs = np.nonzero((out[:, :, 1] > 60) & (out[:, :, 2] == 0))
    assert abs((xs.max() - xs.min()) / 2 - 10) <= 1 and abs((ys.max() - ys.min()) / 2 - 4) <= 1
    assert img.max() == 0  # the input is not modified


def test_pose_overlay_and_contact_sheet_shapes():
    box = trimesh.creation.box(extents=(0.08, 0.05, 0.03))
    img = np.full((120, 160, 3), 90, np.uint8)
    ov = draw_pose_overlay(
        img,
        K,
        np.eye(3),
        np.array([0, 0, 0.5]),
        mesh=(box.vertices, box.faces),
        uv=np.array([[80.0, 60.0]]),
        cov=np.array([np.eye(2)]),
        title="frame 0",
    )
    assert ov.shape == img.shape and (ov != img).any()
    sheet = contact_sheet([ov] * 5, cols=3, tile_width=80, labels=list("abcde"))
    assert sheet.shape == (2 * 60 + 3 * 4, 3 * 80 + 4 * 4, 3)


def _luminance(rgb: np.ndarray) -> np.ndarray:
    """WCAG relative luminance of sRGB uint8 colours."""
    c = rgb.astype(np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return lin @ np.array([0.2126, 0.7152, 0.0722])


def _caption_region(img: np.ndarray, ov: np.ndarray) -> tuple[int, int, int, int]:
    """Bounding box (x0, y0, x1, y1) of the pixels the title changed in the top quarter of the image."""
    h = img.shape[0] // 4
    ys, xs = np.nonzero((ov[:h] != img[:h]).any(axis=2))
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def test_the_caption_is_drawn_on_a_filled_box_with_high_contrast():
    # a busy photo-like background: random colour noise, where an outlined caption cannot be read
    img = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    ov = draw_pose_overlay(img, K, title="frame 17  ADD 12.3 mm  PCK@5 0.82")
    x0, y0, x1, y1 = _caption_region(img, ov)
    box = ov[y0:y1, x0:x1].reshape(-1, 3)
    colours, counts = np.unique(box, axis=0, return_counts=True)
    background = colours[np.argmax(counts)]
    assert counts.max() / len(box) >= 0.6  # the box is filled with one colour (no photo shows through)
    lum = _luminance(box)
    text = box[np.argmax(np.abs(lum - _luminance(background[None])[0]))]  # the glyphs' colour
    l_hi, l_lo = sorted((_luminance(text[None])[0], _luminance(background[None])[0]), reverse=True)
    assert (l_hi + 0.05) / (l_lo + 0.05) >= 7.0  # WCAG AAA contrast between the glyphs and the box
    # the glyphs are really drawn: at least 5 % of the box is close to the text colour
    assert (np.abs(box.astype(int) - text.astype(int)).max(axis=1) <= 40).mean() >= 0.05
    # and the box is no bigger than the caption needs: a single line at the top
    assert y1 - y0 <= 40 and x1 - x0 <= 640


def test_the_caption_box_leaves_the_rest_of_the_image_alone():
    img = np.random.default_rng(1).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    ov = draw_pose_overlay(img, K, title="x")
    x0, y0, x1, y1 = _caption_region(img, ov)
    outside = np.ones(img.shape[:2], bool)
    outside[y0:y1, x0:x1] = False
    assert np.array_equal(ov[outside], img[outside])
