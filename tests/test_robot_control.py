"""Robots in the Control and Convert flows: rendered frames, datasets with joint angles, joint-angle priors over
the protocol."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from keyloc.control.robot_generate import (
    RobotGenerateConfig,
    generate_robot_dataset,
    read_scene_joints,
    render_robot_frame,
    sample_robot_frame,
)
from keyloc.convert.robot import (
    KinematicErrorModel,
    prior_from_joints,
    prior_with_covariance,
    project_keypoints,
    read_T_cam_base,
)
from keyloc.generate.robot_keypoints import joint_origin_keypoints
from keyloc.robot import load_robot

READY = [0, -0.785, 0, -2.356, 0, 1.571, 0.785, 0.02]
SMALL = dict(width=160, height=120, fx=150.0, fy=150.0, cx=79.5, cy=59.5)


@pytest.fixture(scope="module")
def panda(shared_data):
    return load_robot(shared_data / "franka_panda" / "urdf" / "panda.urdf")


@pytest.fixture(scope="module")
def kps(panda):
    return joint_origin_keypoints(panda, "panda_hand")


@pytest.fixture(scope="module")
def frames(panda, kps):
    """Four rendered frames (160x120, collision meshes, distractors on) with their params."""
    from keyloc.render.renderer import Renderer

    cfg = RobotGenerateConfig(**SMALL, scene={"n_distractors_range": [1, 3], "occluder_probability": 0.7})
    meshes = panda.link_meshes("collision")
    with Renderer(cfg.width, cfg.height) as r:
        return cfg, [render_robot_frame(r, sample_robot_frame(cfg, panda, kps, 11, i), panda, meshes, kps)
                     for i in range(4)]  # fmt: skip


def _urdf_parents(urdf_path):
    root = ET.parse(urdf_path).getroot()
    return {j.find("child").get("link"): j.find("parent").get("link") for j in root.findall("joint")}


def test_rendered_keypoints_are_the_fk_projections_of_the_frames_joints(panda, kps, frames):
    cfg, gts = frames
    links = [k.link for k in kps]
    for gt in gts:
        q = np.asarray(gt.params.q)
        R, t = gt.params.pose()
        uv = project_keypoints(panda, q, links, np.zeros((len(kps), 3)), cfg.K(), R, t)
        assert np.abs(gt.uv - uv).max() < 1e-9
        # depth: the camera-frame z of each FK joint origin
        z = np.array([(R @ panda.fk(q)[link][:3, 3] + t)[2] for link in links])
        assert np.abs(gt.z_m - z).max() < 1e-9


def test_visibility_codes_follow_the_link_id_buffer_rule(panda, kps, frames):
    """At each keypoint's pixel: nothing, its own or an adjacent link -> 3; another link -> 2; a distractor -> 1;
    out of the image -> 0. Adjacency is read from the URDF's <joint> elements here."""
    _, gts = frames
    parent = _urdf_parents(panda.urdf_path)
    seen = set()
    for gt in gts:
        n_robot = len(gt.link_of_object)
        for link, (u, v), z, code in zip([k.link for k in kps], gt.uv, gt.z_m, gt.vis):
            c, r = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
            if not (0 <= c < 160 and 0 <= r < 120) or z <= 0:
                assert code == 0
                continue
            k = int(gt.instance[r, c])
            if k == 0:
                want = 3
            elif k <= n_robot:
                other = gt.link_of_object[k - 1]
                want = 3 if other == link or parent.get(other) == link or parent.get(link) == other else 2
                # joint origins lie inside the links: the surface drawn at the pixel is in front of them
                if other == link:
                    assert 0 < gt.depth[r, c] < z
            else:
                want = 1
            assert code == want
            seen.add(int(code))
    assert {2, 3} <= seen  # the frames exercise self-occlusion as well as visibility


def test_frame_prior_is_fk_of_the_measured_joints_through_the_perturbed_camera(panda, kps, frames):
    cfg, gts = frames
    links, xyz = [k.link for k in kps], np.zeros((len(kps), 3))
    for gt in gts:
        p = gt.params
        Rp, tp = p.prior_pose()
        uv, cov = prior_with_covariance(panda, np.asarray(p.q_measured), links, xyz, cfg.K(), Rp, tp,
                                        KinematicErrorModel())  # fmt: skip
        assert np.abs(gt.prior_uv - uv).max() < 1e-9 and np.abs(gt.prior_cov - cov).max() < 1e-9
        # the error model's draw is recorded, and it moves the prior off the truth by a few pixels only
        assert np.abs(np.asarray(p.q_measured) - np.asarray(p.q)).max() < 0.05
        assert np.median(np.linalg.norm(gt.prior_uv - gt.uv, axis=1)) < 15.0


def test_working_pose_mode_samples_near_the_poses_within_limits(panda, kps):
    from keyloc.control.randomize import frame_rng
    from keyloc.control.robot_generate import sample_joints

    cfg = RobotGenerateConfig(
        **SMALL, joint_mode="working", working_poses=(tuple(READY),), working_spread_rad=0.1
    )
    qs = np.stack([sample_joints(cfg, panda, frame_rng(0, i)) for i in range(200)])
    assert np.all(qs >= panda.lower) and np.all(qs <= panda.upper)
    # unclipped joints (2 and 4 of the arm are far from their limits) have the stated spread
    for j in (0, 2):
        assert abs(qs[:, j].std() - 0.1) < 0.02 and abs(qs[:, j].mean() - READY[j]) < 0.03


def test_dataset_joint_angles_read_back_equal_those_written(panda, kps, tmp_path):
    from keyloc.formats.bop_reader import Dataset
    from keyloc.generate.robot_keypoints import load_link_keypoints

    cfg = RobotGenerateConfig(**SMALL)
    summary = generate_robot_dataset(
        panda.urdf_path, 3, tmp_path / "ds", seed=5, config=cfg, tip="panda_hand"
    )
    assert summary["rendered"] == 3
    joints = read_scene_joints(tmp_path / "ds", "train", 0)
    ds = Dataset(tmp_path / "ds")
    assert sorted(joints) == [0, 1, 2] and len(ds) == 3
    for i in range(3):
        p = sample_robot_frame(cfg, panda, kps, 5, i)
        assert joints[i]["names"] == panda.joint_names
        assert np.array_equal(joints[i]["positions"], np.asarray(p.q))  # JSON floats round-trip exactly
        assert np.array_equal(joints[i]["measured"], np.asarray(p.q_measured))
        assert np.array_equal(joints[i]["T_cam_base"]["R"], np.asarray(p.R))
        f = ds.frame(0, i)
        assert np.allclose(f.instances[0].R, p.R, atol=1e-12) and np.allclose(
            f.instances[0].t, p.t, atol=1e-12
        )
    # no rigid prior pose (readers would project link-frame keypoints with it); the robot's is in scene_joints
    assert json.loads((tmp_path / "ds" / "train" / "000000" / "scene_prior.json").read_text())["0"] == []
    assert f.instances[0].prior_R is None
    ks, link_kps = load_link_keypoints(tmp_path / "ds" / "keypoints" / "obj_000001.json")
    assert [k.link for k in link_kps] == [k.link for k in kps]
    # a rerun renders nothing new
    assert (
        generate_robot_dataset(panda.urdf_path, 3, tmp_path / "ds", seed=5, config=cfg, tip="panda_hand")[
            "rendered"
        ]
        == 0
    )


# ------------------------------------------------------------------------------------- joint-angle priors


def _camera():
    K = np.array([[615.0, 0, 319.5], [0, 615.0, 239.5], [0, 0, 1]])
    eye, target = np.array([1.6, 0.4, 0.6]), np.array([0.1, 0, 0.4])
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return K, R, -R @ eye


def test_prior_from_joints_projects_fk_with_the_first_order_covariance(panda, kps):
    K, R, t = _camera()
    names = list(reversed(panda.joint_names))  # any order: matched by name
    doc = {"type": "joints", "names": names, "positions": list(reversed(READY))}
    model = KinematicErrorModel(sigma_q=0.01)
    uv, valid, cov = prior_from_joints(doc, panda, kps, K, R, t, model)
    links, xyz = [k.link for k in kps], np.zeros((len(kps), 3))
    want_uv, want_cov = prior_with_covariance(panda, np.asarray(READY), links, xyz, K, R, t, model)
    assert valid.all() and np.abs(uv - want_uv).max() < 1e-9 and np.abs(cov - want_cov).max() < 1e-12


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"type": "joints", "positions": READY[:7]}, r"expected 8 values"),
        ({"type": "joints", "positions": [math.nan] + READY[1:]}, r"finite"),
        (
            {"type": "joints", "positions": READY[:3] + [0.2] + READY[4:]},
            r"panda_joint4 = 0\.2000 is outside",
        ),
        ({"type": "joints", "names": ["panda_joint1"], "positions": [0.0]}, r"missing \['panda_joint2'"),
        (
            {
                "type": "joints",
                "names": ["elbow"] + [f"panda_joint{i}" for i in range(2, 8)] + ["panda_finger_joint1"],
                "positions": READY,
            },
            r"unknown joint 'elbow'",
        ),
    ],  # fmt: skip
)
def test_bad_joint_vectors_get_a_clear_error(panda, kps, doc, message):
    K, R, t = _camera()
    with pytest.raises(ValueError, match=message):
        prior_from_joints(doc, panda, kps, K, R, t)


def test_joint_within_the_tolerance_beyond_a_limit_is_accepted(panda, kps):
    K, R, t = _camera()
    q = list(READY)
    q[3] = float(panda.upper[3]) + 0.009
    uv, valid, _ = prior_from_joints({"type": "joints", "positions": q}, panda, kps, K, R, t)
    q[3] = float(panda.upper[3])
    uv_clipped, _, _ = prior_from_joints({"type": "joints", "positions": q}, panda, kps, K, R, t)
    assert np.array_equal(uv, uv_clipped)


def test_T_cam_base_is_read_from_the_prior_file_before_the_camera_file():
    _, R, t = _camera()
    cam = {
        "K": [[615.0, 0, 319.5], [0, 615.0, 239.5], [0, 0, 1]],
        "T_cam_base": {"R": R.tolist(), "t": t.tolist()},
    }
    R2, t2 = read_T_cam_base({"type": "joints", "positions": []}, cam)
    assert np.array_equal(R2, R) and np.array_equal(t2, t)
    prior = {"T_cam_base": {"R": np.eye(3).tolist(), "t": [0, 0, 1.0]}}
    assert np.array_equal(read_T_cam_base(prior, cam)[1], [0, 0, 1.0])
    with pytest.raises(ValueError, match="T_cam_base.R: not a rotation"):
        read_T_cam_base({"T_cam_base": {"R": (2 * np.eye(3)).tolist(), "t": [0, 0, 1]}})
    with pytest.raises(ValueError, match="T_cam_base"):
        read_T_cam_base({}, {"K": cam["K"]})


# ----------------------------------------------------------------------------------- over the protocol


def _tiny(prior: bool) -> dict:
    return {
        "model_config": {"name": "roked", "num_keypoints": 7, "output_stride": 16, "decoder_features": [16],
                         "prior_channels": prior},
        "input": {"height": 64, "width": 64},
        "keypoint_names": [f"j{i}" for i in range(7)],
    }  # fmt: skip


def _in_image(uv: np.ndarray, valid: np.ndarray, w: int = 160, h: int = 120) -> np.ndarray:
    return valid & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)


def test_predict_with_joint_angles_over_the_protocol_follows_the_prior(
    panda, kps, frames, nn_service, tmp_path
):
    """A PK network gets the FK prior of a frame's measured joints as prior_uv: its keypoints (one per joint
    origin) follow that prior, and move with it when the joint angles change. The network is one that has learnt
    to trust an exact prior (tests/_strong_robot.py), so its keypoints must land on the prior sent."""
    from _strong_robot import save_prior_following_net

    from protocol.client import Client

    cfg, gts = frames
    gt = gts[0]
    R, t = gt.params.prior_pose()
    q = np.asarray(gt.params.q_measured, dtype=float)
    # other joint angles: the shoulder and the elbow swing (kept within the limits)
    q2 = np.clip(q + [0.0, 0.6, 0.0, 0.6, 0.0, 0.0, 0.0, 0.0], panda.lower, panda.upper)
    priors = []
    for qq in (q, q2):
        doc = {"type": "joints", "names": gt.params.joint_names, "positions": qq.tolist()}
        priors.append(prior_from_joints(doc, panda, kps, cfg.K(), R, t)[:2])
    ckpt = save_prior_following_net(tmp_path / "pk.ckpt", "", [f"j{i}" for i in range(7)])
    with Client(nn_service) as c:
        c.call("load", {"path": str(ckpt)}, timeout_s=60)
        got = []
        for uv, valid in priors:
            res, _ = c.call(
                "predict", {"t": 1}, {"image": gt.rgb, "prior_uv": uv, "prior_valid": valid}, timeout_s=60
            )
            assert res["model"]["uses_priors"] is True and len(res["keypoints"]) == 7
            got.append(np.array([k["uv"] for k in res["keypoints"]]))
    (uv1, ok1), (uv2, ok2) = priors
    ok = _in_image(uv1, ok1) & _in_image(uv2, ok2)
    assert ok.sum() >= 5
    moved = np.linalg.norm(uv2 - uv1, axis=1)[ok]
    assert np.median(moved) > 5.0  # the second prior is elsewhere...
    for (uv, _), pred in zip(priors, got):
        # ...and each answer lands on its prior (measured: within 1.5 px; the second prior moved 8.9 px)
        assert np.max(np.linalg.norm(pred - uv, axis=1)[ok]) < 3.0


def test_predict_without_prior_channels_over_the_protocol_cannot_use_a_prior(frames, nn_service):
    """ROKED (no prior channels) returns one keypoint per joint origin, and a prior sent anyway changes nothing."""
    from protocol.client import Client

    _, gts = frames
    gt = gts[0]
    with Client(nn_service) as c:
        c.call("load", {"config": _tiny(False)}, timeout_s=60)
        res, _ = c.call("predict", {}, {"image": gt.rgb}, timeout_s=60)
        bufs = {"image": gt.rgb, "prior_uv": gt.prior_uv, "prior_valid": gt.prior_valid}
        res2, _ = c.call("predict", {}, bufs, timeout_s=60)
    assert res["model"]["uses_priors"] is False and len(res["keypoints"]) == 7
    uv = np.array([k["uv"] for k in res["keypoints"]])
    assert np.all(np.isfinite(uv)) and np.all((uv > -1) & (uv < 161))
    assert res2["keypoints"] == res["keypoints"]


def test_a_joint_prior_file_round_trip_for_predict(panda, kps, tmp_path):
    """The files that `keyloc predict --prior joints.json` reads: prior, link keypoint set and camera JSON with
    T_cam_base; a bad joint vector in the file is refused with the joint's name."""
    from keyloc.convert.robot import joints_prior_from_files
    from keyloc.generate.robot_keypoints import keypoint_set, urdf_sha256

    K, R, t = _camera()
    kp_path = tmp_path / "kp.json"
    kp_path.write_text(json.dumps(keypoint_set(panda, kps, urdf_sha256(panda.urdf_path)).to_json()))
    cam_path = tmp_path / "cam.json"
    cam_path.write_text(json.dumps({"K": K.tolist(), "width": 640, "height": 480,
                                    "T_cam_base": {"R": R.tolist(), "t": t.tolist()}}))  # fmt: skip
    prior_path = tmp_path / "joints.json"
    prior_path.write_text(json.dumps({"type": "joints", "names": panda.joint_names, "positions": READY}))
    uv, valid, cov, robot, link_kps, (R2, t2), q = joints_prior_from_files(prior_path, kp_path, K, cam_path)
    want = project_keypoints(panda, np.asarray(READY), [k.link for k in kps], np.zeros((7, 3)), K, R, t)
    assert np.abs(uv - want).max() < 1e-9 and valid.all() and cov.shape == (7, 2, 2)
    bad = list(READY)
    bad[0] = 3.5
    prior_path.write_text(json.dumps({"type": "joints", "names": panda.joint_names, "positions": bad}))
    with pytest.raises(ValueError, match="panda_joint1"):
        joints_prior_from_files(prior_path, kp_path, K, cam_path)


def test_joints_without_T_cam_base_give_no_prior_but_fk_points_for_camera_to_base(panda, kps, tmp_path):
    """DREAM's case: joint angles but no calibration. PnP of the keypoints against robot_inputs' base-frame FK
    points (what the predict pipeline's PnP receives as its model points) recovers T_cam_base."""
    from keyloc.convert.pnp import solve_pnp
    from keyloc.convert.refine import pose_delta
    from keyloc.convert.robot import fused_keypoints, robot_inputs
    from keyloc.generate.robot_keypoints import keypoint_set, urdf_sha256

    K, R, t = _camera()
    kp_path = tmp_path / "kp.json"
    kp_path.write_text(json.dumps(keypoint_set(panda, kps, urdf_sha256(panda.urdf_path)).to_json()))
    prior_path = tmp_path / "joints.json"
    q = [0.3, -0.5, 0.2, -2.0, 0.4, 1.9, 0.5, 0.02]
    prior_path.write_text(json.dumps({"type": "joints", "positions": q}))
    r = robot_inputs(prior_path, kp_path, K)
    assert r.T_cam_base is None and r.prior_uv is None and len(r.names) == 7
    uv = project_keypoints(panda, np.asarray(q), [k.link for k in kps], np.zeros((7, 3)), K, R, t)
    res = solve_pnp(r.xyz_base, uv, K, method="sqpnp")
    d = pose_delta(res.R, res.t, R, t)
    assert np.abs(d).max() < 1e-6
    # fusion: equal Gaussians meet halfway; an invalid prior leaves the detection as it is
    cov = np.tile(np.eye(2) * 4.0, (7, 1, 1))
    valid = np.ones(7, bool)
    valid[0] = False
    fused = fused_keypoints(r.names, uv + 2.0, cov, valid, uv, cov)
    assert np.allclose(fused[1]["uv"], uv[1] + 1.0) and np.allclose(fused[1]["cov"], np.eye(2) * 2.0)
    assert np.allclose(fused[0]["uv"], uv[0]) and np.allclose(fused[0]["cov"], cov[0])


@pytest.mark.slow
def test_decimated_visual_meshes_render_the_same_arm_as_the_collision_meshes(panda, kps):
    """The decimated visuals (~2k faces per mesh; loading the ~400k-vertex .dae files takes seconds) and the
    collision meshes cover nearly the same pixels at one frame."""
    from keyloc.render.renderer import Renderer

    cfg = RobotGenerateConfig(**SMALL, scene={"n_distractors_range": [0, 0], "occluder_probability": 0.0})
    p = sample_robot_frame(cfg, panda, kps, 2, 0)
    vis_meshes = panda.link_meshes("visual", max_faces=2000)
    assert all(len(m.faces) <= 2000 for items in vis_meshes.values() for m, _ in items)
    with Renderer(cfg.width, cfg.height) as r:
        a = render_robot_frame(r, p, panda, vis_meshes, kps).mask
        b = render_robot_frame(r, p, panda, panda.link_meshes("collision"), kps).mask
    iou = (a & b).sum() / (a | b).sum()
    assert iou > 0.7
