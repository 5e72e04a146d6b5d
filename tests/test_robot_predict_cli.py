"""`keyloc predict` for a robot: joint angles in, keypoints, camera-to-base pose and FK-fused keypoints out."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from _strong_robot import save_prior_following_net

from keyloc.geometry import look_at
from tests.conftest import REPO

READY = [0, -0.785, 0, -2.356, 0, 1.571, 0.785, 0.0]


@pytest.fixture(scope="module")
def robot_files(shared_data, tmp_path_factory, scene_service, nn_service):
    from keyloc.control.robot_frames import robot_objects
    from keyloc.generate.robot_keypoints import joint_origin_keypoints, keypoint_set, urdf_sha256
    from keyloc.render.renderer import Renderer
    from keyloc.robot import load_robot

    tmp = tmp_path_factory.mktemp("robot")
    panda = load_robot(shared_data / "franka_panda" / "urdf" / "panda.urdf")
    kps = joint_origin_keypoints(panda, "panda_hand")
    ks = keypoint_set(panda, kps, urdf_sha256(panda.urdf_path))
    (tmp / "kp.json").write_text(json.dumps(ks.to_json()))
    K = np.array([[615.0, 0, 319.5], [0, 615.0, 239.5], [0, 0, 1]])
    R, t = look_at(np.array([1.6, 0.4, 0.6]), np.array([0.1, 0, 0.4]), np.array([0, 0, 1.0]))
    cam = {"K": K.tolist(), "width": 640, "height": 480, "T_cam_base": {"R": R.tolist(), "t": t.tolist()}}
    (tmp / "cam.json").write_text(json.dumps(cam))
    (tmp / "joints.json").write_text(
        json.dumps({"type": "joints", "names": panda.joint_names, "positions": READY})
    )
    objects, _ = robot_objects(panda, np.array(READY), panda.link_meshes("collision"), R, t)
    with Renderer(640, 480) as r:
        rgb = r.render(objects, K).rgb
    cv2.imwrite(str(tmp / "frame.png"), rgb[:, :, ::-1])
    # A PK network that trusts its prior (tests/_strong_robot.py), as a checkpoint for this keypoint set
    save_prior_following_net(tmp / "pk.ckpt", ks.sha256, ks.names)
    return tmp


def _predict(tmp, scene, nn, prior="joints.json", camera="cam.json"):
    cmd = [sys.executable, "-m", "clients.cli", "predict", "--model", str(tmp / "pk.ckpt"), "--image",
           str(tmp / "frame.png"), "--camera", str(tmp / camera), "--keypoints", str(tmp / "kp.json"),
           "--prior", str(tmp / prior), "--out", str(tmp / "result.json"), "--mc", "1", "--pnp", "sqpnp",
           "--min-score", "0", "--scene", scene, "--nn", nn]  # fmt: skip
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)


def _angle_deg(Ra, Rb) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(Ra) @ np.asarray(Rb).T) - 1) / 2, -1, 1))))


def test_predict_with_joint_angles_gives_a_camera_to_base_pose_and_fused_keypoints(
    robot_files, scene_service, nn_service
):
    out = _predict(robot_files, scene_service, nn_service)
    assert out.returncode == 0, out.stderr[-2000:]  # a pose
    res = json.loads((robot_files / "result.json").read_text())
    assert res["pose"]["frame"] == "T_cam_base" and res["pose"]["success"]
    assert res["joints"]["positions"] == pytest.approx(READY)
    # T_cam_base is the camera the frame was rendered with (the net puts the keypoints at the FK prior, and PnP
    # against the joints' FK points recovers the camera; measured 1.3 deg, 1 cm)
    cam = json.loads((robot_files / "cam.json").read_text())["T_cam_base"]
    assert _angle_deg(res["pose"]["R"], cam["R"]) < 3.0
    assert np.linalg.norm(np.subtract(res["pose"]["t"], cam["t"])) < 0.05
    assert [k["name"] for k in res["keypoints"]] == [f["name"] for f in res["fused"]]
    for det, fu in zip(res["keypoints"], res["fused"]):
        # the fused covariance is the Gaussian product's: never larger than the detection's
        assert np.trace(fu["cov"]) <= np.trace(det["cov"]) + 1e-9


def test_predict_follows_the_prior_joints_and_calibration(
    robot_files, shared_data, scene_service, nn_service
):
    # Another prior: other joint angles, and a camera file whose T_cam_base is 9 deg and 30 cm off. The keypoints
    # move to the FK projection of the new joints through the new T_cam_base (computed here), and PnP against the
    # new joints' FK points returns the new T_cam_base, not the first one.
    from keyloc.convert.refine import so3_exp
    from keyloc.convert.robot import project_keypoints
    from keyloc.generate.robot_keypoints import load_link_keypoints
    from keyloc.robot import load_robot

    cam = json.loads((robot_files / "cam.json").read_text())
    R0, t0 = np.array(cam["T_cam_base"]["R"]), np.array(cam["T_cam_base"]["t"])
    R1, t1 = so3_exp(np.radians([4.0, 8.0, -3.0])) @ R0, t0 + [0.12, -0.08, 0.25]
    cam["T_cam_base"] = {"R": R1.tolist(), "t": t1.tolist()}
    (robot_files / "cam2.json").write_text(json.dumps(cam))
    q = [0.2, -0.5, 0.3, -2.2, 0.0, 1.9, 0.785, 0.0]
    names = json.loads((robot_files / "joints.json").read_text())["names"]
    (robot_files / "joints2.json").write_text(json.dumps({"type": "joints", "names": names, "positions": q}))
    out = _predict(robot_files, scene_service, nn_service, prior="joints2.json", camera="cam2.json")
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads((robot_files / "result.json").read_text())
    assert res["joints"]["positions"] == pytest.approx(q)
    _, kps = load_link_keypoints(robot_files / "kp.json")
    panda = load_robot(shared_data / "franka_panda" / "urdf" / "panda.urdf")
    want = project_keypoints(panda, np.array(q), [k.link for k in kps], np.array([k.xyz for k in kps]),
                             np.array(cam["K"]), R1, t1)  # fmt: skip
    first = project_keypoints(panda, np.array(READY), [k.link for k in kps], np.array([k.xyz for k in kps]),
                              np.array(cam["K"]), R0, t0)  # fmt: skip
    uv = np.array([k["uv"] for k in res["keypoints"]])
    assert np.median(np.linalg.norm(want - first, axis=1)) > 30  # the two priors are far apart...
    assert np.median(np.linalg.norm(uv - want, axis=1)) < 5  # ...and the keypoints follow the new one
    assert _angle_deg(res["pose"]["R"], R1) < 3.0 and np.linalg.norm(res["pose"]["t"] - t1) < 0.05
    assert _angle_deg(res["pose"]["R"], R0) > 6.0 and np.linalg.norm(res["pose"]["t"] - t0) > 0.2


def test_a_joint_outside_its_limits_is_refused_by_name(robot_files, scene_service, nn_service):
    bad = list(READY)
    bad[3] = 0.5  # panda_joint4's upper limit is -0.0698
    names = json.loads((robot_files / "joints.json").read_text())["names"]
    (robot_files / "bad.json").write_text(json.dumps({"type": "joints", "names": names, "positions": bad}))
    out = _predict(robot_files, scene_service, nn_service, prior="bad.json")
    assert out.returncode == 1 and "panda_joint4" in out.stderr
