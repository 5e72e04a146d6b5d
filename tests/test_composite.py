"""Compositing on the training side (nn_server/two_stage/composite.py): a composite is the render it stands for, its labels
follow the crop exactly, and occluders relabel what they cover."""

from __future__ import annotations

import numpy as np
import pytest

from keyloc.assets import default_object_path


@pytest.fixture(scope="module")
def views():
    from keyloc.control.pool import ViewRenderer
    from keyloc.control.randomize import RandomizationConfig, for_mesh
    from keyloc.mesh import load_mesh

    lm = load_mesh(default_object_path(), "m")
    cfg = for_mesh(
        RandomizationConfig(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5,
                            distance_range_m=(0.25, 0.4), rotation_mode="upright", max_truncation=0.3),
        lm.mesh,
    )  # fmt: skip
    kp = np.asarray(lm.mesh.vertices, np.float64)[::9]
    vr = ViewRenderer(lm.mesh, kp, cfg, seed=11)
    vs = [vr.view(i) for i in range(12)]
    vr.close()
    return lm, cfg, kp, vs


def test_a_shifted_crop_at_scale_one_equals_a_render_with_the_crops_camera(views):
    from keyloc.control.groundtruth import frame_lights
    from keyloc.control.randomize import sample_frame
    from keyloc.render.renderer import Renderer, SceneObject
    from nn_server.two_stage.composite import Backdrops, composite

    lm, cfg, kp, vs = views
    rng = np.random.default_rng(0)
    n_px = n_diff = 0
    with Renderer(256, 256) as r:
        for v in vs[:6]:
            # a 256x256 crop whose top-left corner is a whole pixel (x0, y0) of the full image, on llvmpipe's
            # 64-px tile grid of that image (see keyloc/control/pool.py)
            c = (v.box[:2] + v.box[2:]) / 2
            x0 = int(64 * round((c[0] - 128) / 64))
            y0 = 480 - 256 - int(64 * round((480 - c[1] - 128) / 64))
            A = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0]])
            comp = composite(v, A, (256, 256), rng, Backdrops(None), background=np.zeros((256, 256, 3), np.uint8),
                             effects=False)  # fmt: skip
            p = sample_frame(cfg, 11, v.index)
            R, t = p.pose()
            Kc = p.K_array().copy()
            Kc[0, 2] -= x0
            Kc[1, 2] -= y0
            ref = r.render([SceneObject(lm.mesh, R, t)], Kc, lights=frame_lights(p), ambient=tuple(p.ambient))
            X = kp @ R.T + t
            uv = X[:, :2] / X[:, 2:] * [Kc[0, 0], Kc[1, 1]] + [Kc[0, 2], Kc[1, 2]]
            assert np.abs(comp.uv - uv).max() < 1e-6
            # beyond the full image the crop is black, as a crop of a real image is
            inside_img = np.zeros((256, 256), bool)
            inside_img[max(0, -y0) : 480 - y0, max(0, -x0) : 640 - x0] = True
            assert np.all(comp.image[~inside_img] == 0)
            m = (ref.depth > 0) & inside_img
            d = np.abs(comp.image.astype(int) - ref.rgb.astype(int)).max(axis=-1)[m]
            n_px += int(m.sum())
            n_diff += int((d > 1).sum())
    assert n_diff / n_px < 1e-3, f"{n_diff} of {n_px} object pixels differ by more than one grey level"


def test_occluders_relabel_the_visible_keypoints_they_cover_and_nothing_else(views):
    from nn_server.two_stage.composite import Backdrops, CompositeConfig, composite, crop_affine_for_box

    _, _, _, vs = views
    cfg = CompositeConfig(occluder_p=1.0, n_occluders=(2, 2), occluder_size=(0.3, 0.5), distractor_p=0.0)
    rng = np.random.default_rng(1)
    bd = Backdrops(None, bank_size=8)
    covered = kept = 0
    for k in range(60):
        v = vs[k % len(vs)]
        A = crop_affine_for_box(v.box, (128, 128), 1.25)
        c = composite(v, A, (128, 128), rng, bd, cfg)
        assert c.occluder is not None
        iu = np.clip(np.floor(c.uv[:, 0] + 0.5).astype(int), 0, 127)
        iv = np.clip(np.floor(c.uv[:, 1] + 0.5).astype(int), 0, 127)
        under = c.occluder[iv, iu]
        in_crop = c.vis != 0
        was = np.asarray(v.vis)
        assert np.array_equal(
            c.vis[in_crop & (was == 3) & under], np.ones(int((in_crop & (was == 3) & under).sum()))
        )
        assert np.array_equal(c.vis[in_crop & ~((was == 3) & under)], was[in_crop & ~((was == 3) & under)])
        covered += int((in_crop & (was == 3) & under).sum())
        kept += int((in_crop & (was == 3) & ~under).sum())
    assert covered > 20 and kept > 20  # both cases happened


def test_keypoints_that_leave_the_crop_get_code_zero(views):
    from nn_server.two_stage.composite import Backdrops, composite

    _, _, _, vs = views
    v = vs[0]
    c = (v.box[:2] + v.box[2:]) / 2
    A = np.array([[1.0, 0.0, 32 - c[0]], [0.0, 1.0, 32 - c[1]]])  # a 64x64 crop: the object's edges leave it
    comp = composite(v, A, (64, 64), np.random.default_rng(0), Backdrops(None, bank_size=4), effects=False)
    out = (comp.uv < -0.5).any(axis=1) | (comp.uv >= 63.5).any(axis=1)
    assert (
        out.any() and np.all(comp.vis[out] == 0) and np.array_equal(comp.vis[~out], np.asarray(v.vis)[~out])
    )


def test_a_background_folder_without_a_readable_image_is_one_clear_error(tmp_path):
    from nn_server.two_stage.composite import PhotoBank

    (tmp_path / "notes.txt").write_text("no photos here")
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match=f"--backgrounds {tmp_path}: no readable image"):
        PhotoBank(str(tmp_path))


def test_photo_backgrounds_come_from_the_folder(tmp_path):
    import cv2

    from nn_server.two_stage.composite import Backdrops, PhotoBank

    img = np.zeros((60, 80, 3), np.uint8)
    img[:, :, 2] = 200  # channel 2 of BGR on disk: red, RGB channel 0 once read
    cv2.imwrite(str(tmp_path / "blue.png"), img)
    bd = Backdrops(PhotoBank(str(tmp_path)), bank_size=4)
    out = bd.background(np.random.default_rng(0), (32, 32), photo_p=1.0)
    assert out.shape == (32, 32, 3) and np.all(out[..., 0] == 200) and np.all(out[..., 1:] == 0)
