"""The cheaper compositing keeps what it composites (nn_server/two_stage/composite.py): shapes and fills drawn in
their boxes are the whole-canvas ones, the view's warp is the anti-aliased warp of the patch, and the banked
backgrounds, remade less often, keep their statistics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from keyloc.assets import default_object_path


@pytest.fixture(scope="module")
def views():
    from keyloc.control.pool import ViewRenderer
    from keyloc.control.randomize import RandomizationConfig, for_mesh
    from keyloc.mesh import load_mesh

    lm = load_mesh(default_object_path(), "m")
    cfg = for_mesh(RandomizationConfig(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5,
                                       distance_range_m=(0.25, 0.4), rotation_mode="upright"), lm.mesh)  # fmt: skip
    vr = ViewRenderer(lm.mesh, np.asarray(lm.mesh.vertices)[::9], cfg, seed=4)
    vs = [vr.view(i) for i in range(16)]
    vr.close()
    return vs


def _whole_canvas_shape(rng, out_hw, centre, radius):
    """The shapes as drawn before, on the whole canvas (the same draws)."""
    m = np.zeros(out_hw, np.uint8)
    kind = int(rng.integers(3))
    cx, cy = float(centre[0]), float(centre[1])
    if kind == 0:
        axes = (max(1, int(radius * rng.uniform(0.5, 1.0))), max(1, int(radius * rng.uniform(0.3, 1.0))))
        cv2.ellipse(m, (int(round(cx)), int(round(cy))), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        return m.astype(bool)
    if kind == 1:
        n = int(rng.integers(3, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = radius * rng.uniform(0.4, 1.0, n)
        pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], axis=1)
    else:
        a = rng.uniform(0, np.pi)
        d = np.array([np.cos(a), np.sin(a)]) * radius
        n_ = np.array([-d[1], d[0]]) * rng.uniform(0.15, 0.5)
        c = np.array([cx, cy])
        pts = np.stack([c + d + n_, c - d + n_, c - d - n_, c + d - n_])
    cv2.fillPoly(m, [np.round(pts).astype(np.int32)], 1)
    return m.astype(bool)


def test_shapes_drawn_in_their_box_are_the_whole_canvas_shapes():
    from nn_server.two_stage.composite import shape_mask

    rng = np.random.default_rng(0)
    for k in range(300):  # centres inside, near and beyond the edges; small and large radii
        centre, radius = rng.uniform(-30, 126, size=2), float(rng.uniform(2, 70))
        seed = int(rng.integers(1 << 30))
        got = shape_mask(np.random.default_rng(seed), (96, 96), centre, radius)
        assert np.array_equal(
            got, _whole_canvas_shape(np.random.default_rng(seed), (96, 96), centre, radius)
        ), k


def test_a_fill_made_for_a_box_is_that_box_of_the_whole_canvas_fill():
    from nn_server.two_stage.composite import Backdrops

    bd = Backdrops(None, seed=3, bank_size=8)
    bd.procedural.refresh_every = 0
    rng = np.random.default_rng(1)
    for _ in range(100):
        x0, y0 = (int(v) for v in rng.integers(0, 80, size=2))
        x1, y1 = x0 + int(rng.integers(1, 97 - x0)), y0 + int(rng.integers(1, 97 - y0))
        seed = int(rng.integers(1 << 30))
        whole = bd.fill(np.random.default_rng(seed), (96, 96))
        part = bd.fill(np.random.default_rng(seed), (96, 96), (x0, y0, x1, y1))
        assert np.abs(part.astype(int) - whole[y0:y1, x0:x1].astype(int)).max() <= 1


def _reference_warp(rgba, M, out_hw):
    """keyloc.affine.warp of the patch set in its surroundings (premultiplied: zeros), the full-canvas warp."""
    from keyloc.affine import compose, warp

    P = 40
    big = cv2.copyMakeBorder(rgba, P, P, P, P, cv2.BORDER_CONSTANT, value=0)
    return warp(big, compose(M, np.array([[1.0, 0.0, -P], [0.0, 1.0, -P]])), out_hw)


def _centroid(alpha):
    a = alpha.astype(np.float64)
    yy, xx = np.mgrid[: a.shape[0], : a.shape[1]]
    return np.array([(a * xx).sum(), (a * yy).sum()]) / a.sum()


@pytest.mark.parametrize(
    "out_hw, scale", [((96, 96), None), ((48, 48), None), ((120, 160), 0.25), ((96, 96), 2.0)]
)
def test_the_views_warp_in_its_box_is_the_anti_aliased_warp_of_the_patch(views, out_hw, scale):
    from keyloc.affine import crop_affine_for_box
    from nn_server.two_stage.composite import shift_affine, warp_region

    rng = np.random.default_rng(2)
    diffs, shifts = [], []
    for v in views:
        if scale is None:  # a keypoint-stage crop with its jitter (shrinks 2-4x)
            A = crop_affine_for_box(v.box, out_hw, 1.25, rng, (0.85, 1.15), 0.1)
        else:  # the localiser's downscaled image, or a 2x blow-up (no filter)
            A = np.array([[scale, 0.0, 0.5 * scale - 0.5], [0.0, scale, 0.5 * scale - 0.5]])
            if scale > 1:  # about the box centre
                A[:, 2] = -scale * (v.box[:2] + v.box[2:]) / 2 + np.array([out_hw[1], out_hw[0]]) / 2
        M = shift_affine(A, v.origin)
        ref = _reference_warp(v.rgba, M, out_hw)
        got = np.zeros_like(ref)
        w, (x0, y0, x1, y1) = warp_region(v.rgba, M, out_hw)
        got[y0:y1, x0:x1] = w
        assert (
            not ref[: max(0, y0)].any()
            and not ref[y1:].any()
            and not ref[:, :x0].any()
            and not ref[:, x1:].any()
        )
        diffs.append(np.abs(got.astype(int) - ref.astype(int)).ravel())
        shifts.append(np.abs(_centroid(got[..., 3]) - _centroid(ref[..., 3])).max())
    d = np.concatenate(diffs)
    if scale is not None and scale > 1:
        assert d.max() <= 1  # bilinear alone: the same samples
    else:  # a pyramid level, then the rest of the Gaussian: the same filter to a grey level on average
        assert d.mean() < 1.0 and np.mean(d > 2) < 0.1
    assert max(shifts) < 0.06  # the silhouette lands where its keypoints go (px)


def test_composites_on_banked_backgrounds_keep_the_statistics_of_backgrounds_made_afresh(views):
    from nn_server.two_stage.composite import Backdrops
    from nn_server.two_stage.data import Sampler, TwoStageConfig

    sampler = Sampler(TwoStageConfig())

    def run(refresh_every):  # 64: the default bank; 1: a new background made for every draw
        bd = Backdrops(None, seed=5)  # the default bank, 256 images
        bd.procedural.refresh_every = refresh_every
        rng = np.random.default_rng(6)
        stats, vis = [], []
        for k in range(1200):
            c = sampler.keypoint_sample(views[k % len(views)], rng, bd)
            im = c.image.astype(np.float64)
            stats.append([im.mean(), im.std(), np.abs(np.diff(im, axis=1)).mean()])
            vis.append(c.vis)
        return np.array(stats), np.array(vis)

    (a, va), (b, vb) = run(64), run(1)
    # per composite: brightness, contrast, edge energy; means within 0.15 of their spread, spreads within 25 %
    assert np.all(np.abs(a.mean(axis=0) - b.mean(axis=0)) < 0.15 * b.std(axis=0))
    assert np.all(np.abs(a.std(axis=0) / b.std(axis=0) - 1.0) < 0.25)
    # the same clutter, so the same ground-truth relabelling of occluded keypoints
    assert np.array_equal(va, vb) and (va == 1).any()
