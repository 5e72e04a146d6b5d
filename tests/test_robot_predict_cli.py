"""`keyloc predict` for a robot: joint angles in, keypoints, camera-to-base pose and FK-fused keypoints out."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from scene_server.geometry import look_at
from tests.conftest import REPO

READY = [0, -0.785, 0, -2.356, 0, 1.571, 0.785, 0.0]


@pytest.fixture(scope="module")
def robot_files(shared_data, tmp_path_factory, scene_service, nn_service):
    from protocol.client import Client
    from scene_server.control.robot_frames import robot_objects
    from scene_server.generate.robot_keypoints import joint_origin_keypoints, keypoint_set, urdf_sha256
    from scene_server.render import Renderer
    from scene_server.robot import load_robot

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
    # an (untrained) PK-ROKED checkpoint for this keypoint set, written by the NN service's own `save`
    config = {
        "model_config": {"name": "roked", "num_keypoints": 7, "output_stride": 16, "decoder_features": [16],
                         "prior_channels": True},
        "input": {"height": 64, "width": 64},
        "keypoints_sha256": ks.sha256,
        "keypoint_names": ks.names,
    }  # fmt: skip
    with Client(nn_service) as c:
        c.call("load", {"config": config}, timeout_s=120)
        c.call("save", {"path": str(tmp / "pk.ckpt")}, timeout_s=120)
    return tmp


def _predict(tmp, scene, nn, prior="joints.json"):
    cmd = [sys.executable, "-m", "clients.cli", "predict", "--model", str(tmp / "pk.ckpt"), "--image",
           str(tmp / "frame.png"), "--camera", str(tmp / "cam.json"), "--keypoints", str(tmp / "kp.json"),
           "--prior", str(tmp / prior), "--out", str(tmp / "result.json"), "--mc", "2", "--pnp", "sqpnp",
           "--min-score", "0", "--scene", scene, "--nn", nn]  # fmt: skip
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)


def test_predict_with_joint_angles_gives_a_camera_to_base_pose_and_fused_keypoints(
    robot_files, scene_service, nn_service
):
    out = _predict(robot_files, scene_service, nn_service)
    assert out.returncode in (0, 2), out.stderr[-2000:]  # 2: an untrained net may leave PnP without a pose
    res = json.loads((robot_files / "result.json").read_text())
    assert res["pose"]["frame"] == "T_cam_base"
    assert res["joints"]["positions"] == pytest.approx(READY)
    assert [k["name"] for k in res["keypoints"]] == [f["name"] for f in res["fused"]]
    for det, fu in zip(res["keypoints"], res["fused"]):
        # the fused covariance is the Gaussian product's: never larger than the detection's
        assert np.trace(fu["cov"]) <= np.trace(det["cov"]) + 1e-9


def test_a_joint_outside_its_limits_is_refused_by_name(robot_files, scene_service, nn_service):
    bad = list(READY)
    bad[3] = 0.5  # panda_joint4's upper limit is -0.0698
    names = json.loads((robot_files / "joints.json").read_text())["names"]
    (robot_files / "bad.json").write_text(json.dumps({"type": "joints", "names": names, "positions": bad}))
    out = _predict(robot_files, scene_service, nn_service, prior="bad.json")
    assert out.returncode == 1 and "panda_joint4" in out.stderr
