"""Ground truth of randomized frames agrees with the render it comes from (several seeds, real occluders)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _control_common import small_config, write_object

from keyloc.control.groundtruth import render_frame
from keyloc.control.randomize import for_mesh, sample_frame
from keyloc.mesh import load_mesh


@pytest.fixture(scope="module")
def obj(tmp_path_factory):
    mesh_path, _kp_path, xyz = write_object(tmp_path_factory.mktemp("gtobj"), n_kp=40)
    return load_mesh(mesh_path, "m").mesh, xyz


@pytest.fixture(scope="module")
def renderer():
    from keyloc.render.renderer import Renderer

    r = Renderer(320, 240)
    yield r
    r.close()


def _frames(obj, renderer, occluder: bool, seeds=(0, 1, 2), per_seed=2):
    mesh, xyz = obj
    cfg = for_mesh(small_config(occluder_probability=1.0 if occluder else 0.0, max_truncation=0.0), mesh)
    out = []
    for seed in seeds:
        for index in range(per_seed):
            p = sample_frame(cfg, seed, index)
            out.append(render_frame(renderer, p, mesh, xyz, want_face_id=True))
    return out


@pytest.fixture(scope="module")
def occluded_frames(obj, renderer):
    return _frames(obj, renderer, occluder=True)


@pytest.fixture(scope="module")
def clear_frames(obj, renderer):
    return _frames(obj, renderer, occluder=False, seeds=(5, 6), per_seed=2)


def _pix(uv):
    return np.floor(uv + 0.5).astype(int)


def test_occluders_really_occlude_keypoints(occluded_frames):
    n_occ = sum(int((f.instances[0].vis == 1).sum()) for f in occluded_frames)
    assert n_occ >= 3, "no keypoint hidden by an occluder: the occluder placement does not work"
    # every occluded frame has an occluder whose pixels cover part of the object's full mask
    for f in occluded_frames:
        inst = f.instances[0]
        hidden = inst.mask & ~inst.mask_visib
        assert hidden.any()
        assert (f.instance[hidden] >= 2).all()


@pytest.mark.parametrize("which", ["occluded_frames", "clear_frames"])
def test_visible_keypoints_on_visible_mask_and_depth(request, which):
    frames = request.getfixturevalue(which)
    checked = 0
    for f in frames:
        inst = f.instances[0]
        H, W = f.depth.shape
        for k in np.nonzero(inst.vis == 3)[0]:
            u, v = inst.uv[k]
            iu, iv = _pix(inst.uv[k])
            assert inst.mask_visib[iv, iu], "a visible keypoint off the visible mask"
            # inverse depth is affine in (u, v) on a plane, so bilinear interpolation between the four pixel
            # centres around (u, v) is exact when all four lie on the keypoint's face
            u0, v0 = int(np.floor(u)), int(np.floor(v))
            if not (0 <= u0 and u0 + 1 < W and 0 <= v0 and v0 + 1 < H):
                continue
            faces = f.face_id[v0 : v0 + 2, u0 : u0 + 2]
            inst_block = f.instance[v0 : v0 + 2, u0 : u0 + 2]
            if not ((faces == faces[0, 0]).all() and (inst_block == 1).all()):
                continue
            a, b = u - u0, v - v0
            inv = 1.0 / f.depth[v0 : v0 + 2, u0 : u0 + 2].astype(np.float64)
            inv_uv = (
                (1 - a) * (1 - b) * inv[0, 0]
                + a * (1 - b) * inv[0, 1]
                + (1 - a) * b * inv[1, 0]
                + a * b * inv[1, 1]
            )
            assert abs(1.0 / inv_uv - inst.z_m[k]) < 1e-5
            checked += 1
    assert checked >= 10


def test_occluded_keypoints_behind_another_surface(occluded_frames):
    for f in occluded_frames:
        inst = f.instances[0]
        for k in np.nonzero(inst.vis == 1)[0]:
            iu, iv = _pix(inst.uv[k])
            assert f.instance[iv, iu] >= 2, "occluded by another object, but the pixel shows no other object"
            assert f.depth[iv, iu] < inst.z_m[k], "the occluding surface is not in front of the keypoint"
            assert inst.mask[iv, iu], "the keypoint's pixel is outside the object's own silhouette"


def test_self_occluded_keypoints_behind_the_object_itself(clear_frames, occluded_frames):
    n = 0
    for f in clear_frames + occluded_frames:
        inst = f.instances[0]
        for k in np.nonzero(inst.vis == 2)[0]:
            iu, iv = _pix(inst.uv[k])
            assert f.depth[iv, iu] < inst.z_m[k] - 1e-3
            n += 1
    assert n >= 10


def test_boxes_counts_and_fraction_follow_bop_definitions(clear_frames, occluded_frames):
    for f in clear_frames + occluded_frames:
        inst = f.instances[0]
        assert not (inst.mask_visib & ~inst.mask).any(), "visible mask not inside the full mask"
        ys, xs = np.nonzero(inst.mask)
        assert inst.bbox_obj == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
        ys, xs = np.nonzero(inst.mask_visib)
        assert inst.bbox_visib == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
        assert inst.px_count_all == inst.mask.sum() == inst.px_count_valid
        assert inst.px_count_visib == inst.mask_visib.sum()
        assert inst.visib_fract == pytest.approx(inst.mask_visib.sum() / inst.mask.sum())
        # the depth image is the nearest surface: never behind the object's own depth
        assert (f.depth[inst.mask] > 0).all()


def test_truncated_object_box_extends_beyond_the_image(obj, renderer):
    mesh, xyz = obj
    cfg = for_mesh(small_config(occluder_probability=0.0, n_distractors_range=(0, 0)), mesh)
    p = sample_frame(cfg, 0, 0)
    # push the object half out of the left border
    K = p.K_array()
    R, t = p.pose()
    c = np.asarray(cfg.object_center_m)
    zc = (R @ c + t)[2]
    t = t + np.array([(-K[0, 2] / K[0, 0]) * zc - (R @ c + t)[0], 0.0, 0.0])
    p = dataclasses.replace(p, t=t.tolist())
    f = render_frame(renderer, p, mesh, xyz)
    inst = f.instances[0]
    from keyloc.camera import project

    uv, _ = project(np.asarray(mesh.vertices), K, R, t)
    assert inst.bbox_obj[0] < 0 and abs(inst.bbox_obj[0] - uv[:, 0].min()) < 1.5
    assert inst.px_count_all > inst.mask.sum() > 0
    assert (inst.vis[uv_outside(inst.uv, 320, 240)] == 0).all()
    assert (inst.vis == 0).any()


def uv_outside(uv, w, h):
    return (uv[:, 0] < -0.5) | (uv[:, 0] >= w - 0.5) | (uv[:, 1] < -0.5) | (uv[:, 1] >= h - 0.5)


def test_prior_pose_error_within_configured_bounds(obj):
    mesh, _ = obj
    cfg = for_mesh(small_config(prior_rot_max_deg=5.0, prior_trans_ball_m=0.02), mesh)
    angles, dts = [], []
    for i in range(200):
        p = sample_frame(cfg, 11, i)
        R, t = p.pose()
        Rp, tp = p.prior_pose()
        dR = Rp @ R.T
        angles.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        dts.append(np.linalg.norm(tp - t))
        assert angles[-1] == pytest.approx(p.prior_error["angle_deg"], abs=1e-6)
    assert max(angles) <= 5.0 + 1e-9 and max(angles) > 4.0
    assert max(dts) <= 0.02 + 1e-12 and max(dts) > 0.015
