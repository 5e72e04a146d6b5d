"""Articulated robots: FK, joint keypoints, link-id visibility, the kinematic prior, camera-to-base PnP."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from keyloc.convert.refine import pose_delta, so3_exp
from keyloc.convert.robot import (
    KinematicErrorModel,
    camera_to_base,
    fuse,
    prior_by_sampling,
    prior_with_covariance,
    project_keypoints,
)
from keyloc.generate.robot_keypoints import joint_origin_keypoints
from keyloc.geometry import look_at
from keyloc.robot import load_robot

READY = np.array([0, -0.785, 0, -2.356, 0, 1.571, 0.785, 0.0])


@pytest.fixture(scope="module")
def panda(shared_data):
    return load_robot(shared_data / "franka_panda" / "urdf" / "panda.urdf")


@pytest.fixture(scope="module")
def kps(panda):
    return joint_origin_keypoints(panda, "panda_hand")


def _rpy(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _independent_chain(urdf_path, q_by_name, tip):
    """FK written out from the URDF's <origin>/<axis> elements: T = Π origin·Rot(axis, q)."""
    root = ET.parse(urdf_path).getroot()
    joints = {j.find("child").get("link"): j for j in root.findall("joint")}
    chain = []
    link = tip
    while link in joints:
        chain.append(joints[link])
        link = joints[link].find("parent").get("link")
    T = np.eye(4)
    for j in reversed(chain):
        o = j.find("origin")
        xyz = np.array([float(v) for v in o.get("xyz", "0 0 0").split()])
        rpy = [float(v) for v in o.get("rpy", "0 0 0").split()]
        A = np.eye(4)
        A[:3, :3] = _rpy(*rpy)
        A[:3, 3] = xyz
        M = np.eye(4)
        if j.get("type") == "revolute":
            axis = np.array([float(v) for v in j.find("axis").get("xyz").split()])
            M[:3, :3] = so3_exp(axis * q_by_name[j.get("name")])
        T = T @ A @ M
    return T


def test_fk_at_the_ready_pose_puts_the_hand_where_the_provenance_says(panda):
    hand = panda.fk(READY)["panda_hand"][:3, 3]
    assert np.allclose(hand, [0.307, 0.000, 0.590], atol=5e-4)  # PROVENANCE gives 3 decimals


def test_fk_equals_an_independent_chain_of_the_urdf_elements(panda):
    rng = np.random.default_rng(5)
    for _ in range(5):
        q = rng.uniform(panda.lower, panda.upper)
        T = panda.fk(q)
        for tip in ("panda_link3", "panda_link7", "panda_hand"):
            ref = _independent_chain(panda.urdf_path, dict(zip(panda.joint_names, q)), tip)
            assert np.abs(T[tip] - ref).max() < 1e-9


def test_joint_origin_keypoints_are_dreams_panda_set(kps):
    assert [k.link for k in kps] == [
        "panda_link0",
        "panda_link2",
        "panda_link3",
        "panda_link4",
        "panda_link6",
        "panda_link7",
        "panda_hand",
    ]


def test_joint_vectors_are_checked_against_length_nan_and_limits(panda):
    q = READY.copy()
    q[3] = panda.upper[3] + 0.005  # within the 0.01 rad tolerance: accepted and clipped
    assert panda.check_q(q)[3] == panda.upper[3]
    for bad, word in [(READY[:5], "expected 8"), (np.full(8, np.nan), "finite")]:
        with pytest.raises(ValueError, match=word):
            panda.check_q(bad)
    q[3] = panda.upper[3] + 0.02
    with pytest.raises(ValueError, match="panda_joint4"):
        panda.check_q(q)


def test_link_id_buffer_gives_self_occlusion_where_a_known_link_covers_a_joint(panda, kps):
    """From straight above the ready pose, link5 (the forearm) hides the base origin (link0's keypoint)."""
    from keyloc.control.robot_frames import keypoint_visibility, robot_objects
    from keyloc.render.renderer import Renderer

    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    eye = np.array([0.0, 0.0, 2.0])
    R, t = look_at(eye, np.array([0.1, 0, 0.4]), np.array([1.0, 0, 0]))
    meshes = panda.link_meshes("collision")
    objects, owners = robot_objects(panda, READY, meshes, R, t)
    with Renderer(640, 480) as r:
        res = r.render(objects, K, rgb=False)
    links = [k.link for k in kps]
    xyz = np.zeros((len(kps), 3))
    uv = project_keypoints(panda, READY, links, xyz, K, R, t)
    z = (panda.link_points(READY, links, xyz) @ R.T + t)[:, 2]
    vis = dict(zip(links, keypoint_visibility(panda, links, uv, z, res.instance, owners)))
    # independent check of what covers the base origin: the first hit of the camera ray on the posed meshes
    T = panda.fk(READY)
    d = -eye / np.linalg.norm(eye)
    first, best = None, np.inf
    for link, items in meshes.items():
        for m, Tm in items:
            mm = m.copy()
            mm.apply_transform(T[link] @ Tm)
            hits, _, _ = mm.ray.intersects_location([eye], [d])
            for h in hits:
                if np.linalg.norm(h - eye) < best:
                    best, first = np.linalg.norm(h - eye), link
    assert first == "panda_link5"
    assert vis["panda_link0"] == 2  # self-occluded: link5 is not adjacent to link0
    assert vis["panda_link4"] == 3  # its own link shows at its pixel


def test_pnp_from_perfect_keypoints_recovers_camera_to_base(panda, kps):
    K = np.array([[615.0, 0, 320.0], [0, 615.0, 240.0], [0, 0, 1]])
    R, t = look_at(np.array([1.6, 0.4, 0.6]), np.array([0.1, 0, 0.4]), np.array([0, 0, 1.0]))
    q = np.array([0.3, -0.5, 0.2, -2.0, 0.4, 1.9, 0.5, 0.02])
    links = [k.link for k in kps]
    xyz = np.zeros((len(kps), 3))
    uv = project_keypoints(panda, q, links, xyz, K, R, t)
    res = camera_to_base(panda, q, links, xyz, uv, K)
    d = pose_delta(res.R, res.t, R, t)
    assert np.abs(d[:3]).max() < 1e-6 and np.abs(d[3:]).max() < 1e-6


def test_pnp_under_pixel_noise_stays_within_its_bound(panda, kps):
    """1 px noise, 7 keypoints, camera 1.7 m away: the median error over 50 trials stays under 2 deg and 5 cm."""
    K = np.array([[615.0, 0, 320.0], [0, 615.0, 240.0], [0, 0, 1]])
    R, t = look_at(np.array([1.6, 0.4, 0.6]), np.array([0.1, 0, 0.4]), np.array([0, 0, 1.0]))
    q = np.array([0.3, -0.5, 0.2, -2.0, 0.4, 1.9, 0.5, 0.02])
    links = [k.link for k in kps]
    xyz = np.zeros((len(kps), 3))
    uv = project_keypoints(panda, q, links, xyz, K, R, t)
    rng = np.random.default_rng(0)
    rot, tr = [], []
    for _ in range(50):
        res = camera_to_base(panda, q, links, xyz, uv + rng.normal(0, 1.0, uv.shape), K)
        d = pose_delta(res.R, res.t, R, t)
        rot.append(np.degrees(np.linalg.norm(d[:3])))
        tr.append(np.linalg.norm(d[3:]))
    assert np.median(rot) < 2.0 and np.median(tr) < 0.05


def test_first_order_prior_covariance_matches_sampling(panda, kps):
    K = np.array([[615.0, 0, 320.0], [0, 615.0, 240.0], [0, 0, 1]])
    R, t = look_at(np.array([1.6, 0.4, 0.6]), np.array([0.1, 0, 0.4]), np.array([0, 0, 1.0]))
    links = [k.link for k in kps]
    xyz = np.zeros((len(kps), 3))
    model = KinematicErrorModel(sigma_q=0.01, sigma_R=np.deg2rad(0.5), sigma_t=0.005)
    uv, cov = prior_with_covariance(panda, READY, links, xyz, K, R, t, model)
    uv_s, cov_s = prior_by_sampling(panda, READY, links, xyz, K, R, t, model, n=2000, seed=1)
    assert np.abs(uv - uv_s).max() < 0.5
    tr, tr_s = np.trace(cov, axis1=1, axis2=2), np.trace(cov_s, axis1=1, axis2=2)
    assert np.all(np.abs(tr_s / tr - 1) < 0.15)


def test_fusion_of_equal_gaussians_is_the_midpoint_with_half_the_covariance():
    cov = np.array([[[4.0, 1.0], [1.0, 2.0]]])
    uv, c = fuse(np.array([[10.0, 20.0]]), cov, np.array([[12.0, 18.0]]), cov)
    assert np.allclose(uv, [[11.0, 19.0]]) and np.allclose(c, cov / 2)


def test_stretched_arm_gives_a_large_pose_covariance_not_false_confidence(panda, kps):
    """Nearly collinear keypoints (the arm stretched straight up: the only offsets from the vertical line are the
    8 cm link offsets) leave the rotation about that line weakly observed, and cov6 says so: with 1 px keypoint
    noise its largest rotation standard deviation is over 1 degree, more than 3x that of the bent ready pose."""
    K = np.array([[615.0, 0, 320.0], [0, 615.0, 240.0], [0, 0, 1]])
    R, t = look_at(np.array([1.8, 0.3, 0.6]), np.array([0.0, 0, 0.5]), np.array([0, 0, 1.0]))
    links = [k.link for k in kps]
    xyz = np.zeros((len(kps), 3))
    cov_px = np.tile(np.eye(2), (len(kps), 1, 1))
    out = {}
    for name, q in {"bent": READY, "stretched": np.array([0, 0, 0, -0.07, 0, 0.0, 0, 0])}.items():
        q = panda.check_q(q)
        uv = project_keypoints(panda, q, links, xyz, K, R, t)
        res = camera_to_base(panda, q, links, xyz, uv, K, cov=cov_px, method="sqpnp", refine="weighted")
        out[name] = res.cov6
    rot_sd = {k: np.sqrt(np.linalg.eigvalsh(v[:3, :3]).max()) for k, v in out.items()}
    assert rot_sd["stretched"] > 3 * rot_sd["bent"]
    assert np.degrees(rot_sd["stretched"]) > 1.0


def test_rigid_seeders_run_per_link_and_give_link_frame_surface_points(panda):
    from keyloc.generate.robot_keypoints import seed_link_keypoints

    links = ["panda_link2", "panda_link4", "panda_hand"]
    kps = seed_link_keypoints(panda, "fps", 3, links=links, seed=1, views=12)
    again = seed_link_keypoints(panda, "fps", 3, links=links, seed=1, views=12)
    assert [k.link for k in kps] == [link for link in links for _ in range(3)]
    assert all(np.array_equal(a.xyz, b.xyz) for a, b in zip(kps, again))  # reproducible with a seed
    meshes = panda.link_meshes("collision")
    for k in kps:
        m, T = meshes[k.link][0]
        mm = m.copy()
        mm.apply_transform(T)
        _, dist, _ = mm.nearest.on_surface([k.xyz])
        assert dist[0] < 1e-6 * mm.scale  # on the link's own surface, in the link frame
