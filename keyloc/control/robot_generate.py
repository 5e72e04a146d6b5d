"""Control for robots: randomized frames of a posed URDF arm, their ground truth, and BOP-style datasets.

One frame is `sample_robot_frame(config, robot, keypoints, seed, index)`: every value comes from
`frame_rng(seed, index)` (control/randomize.py), so a frame depends on (seed, index) only. It draws, in order:
1. the joint vector q: uniform within the limits (`joint_mode="uniform"`), or a working pose picked at random
   plus N(0, working_spread_rad²) per joint, clipped to the limits (`joint_mode="working"`);
2. the camera around the base: a look-at target at the keypoints' box centre plus a jitter (uniform in a
   ball of look_at_jitter_m), a distance, an elevation above the base's x-y plane and an azimuth about its
   z axis, a roll about the optical axis; redrawn (up to 20 times) until min_keypoints_in_frame keypoints
   project into the image;
3. lights, background and distractors/occluders with the object pipeline's own samplers (randomize.py),
   treating the arm's bounding sphere as the object; the robot's colour (one grey level plus a tint);
4. the kinematic prior: measured joints q + N(0, σ_q²) (clipped to the limits: an encoder at a hard stop reads
   the stop) and a calibrated T_cam_base perturbed by δθ ~ N(0, σ_R²·I), δt ~ N(0, σ_t²·I), applied as
   R ← exp([δθ]×)·R, t ← t + δt (the cov6 convention). prior_uv is FK of the measured joints seen through the
   perturbed camera, with the first-order covariance of that error model (convert/robot.py).

`render_robot_frame` renders it with one SceneObject per link mesh, so the instance buffer is the link-id
buffer, and computes the ground truth: uv and z of each keypoint by FK and projection, and visibility codes by
the link-id rule of control/robot_frames.py (3 visible: its own or an adjacent link, or nothing, at its pixel;
2 self-occluded: another link; 1 occluded: a distractor; 0 outside the image).

`generate_robot_dataset` writes frames with the BOP writer (control/bop_writer.py): scene_gt holds T_cam_base
as cam_R_m2c/cam_t_m2c (mm), scene_kp the keypoints, and the extension file scene_joints.json the joint angles,
the perturbed T_cam_base and the FK prior (docs/guide/robots.md). scene_prior.json stays empty: readers of rigid
datasets project the keypoint xyz with it, which for link-frame keypoints would be wrong.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from keyloc.control.groundtruth import extra_objects, frame_lights
from keyloc.control.randomize import (
    BackgroundParams,
    ExtraObjectParams,
    JsonFields,
    LightParams,
    RandomizationConfig,
    SceneParams,
    _sample_background,
    _sample_extras,
    _sample_lights,
    frame_rng,
    json_ready,
    look_rotation,
    rot_z,
)
from keyloc.formats.bop_writer import (
    DEPTH_SCALE,
    FRAMES_PER_SCENE,
    DatasetWriter,
    atomic_write_json,
    scene_and_image,
)
from keyloc.pixels import intrinsics, on_image

JOINT_MODES = ("uniform", "working")
MESH_KINDS = ("collision", "visual")
JOINTS_FILE = "scene_joints.json"
JOINTS_RECORDS_DIR = "keyloc_joints"
ROBOT_OBJ_ID = 1


@dataclass
class RobotGenerateConfig(JsonFields):
    """Every knob of a randomized robot frame (angles in degrees only where the name ends in _deg)."""

    width: int = 640
    height: int = 480
    fx: float = 615.0
    fy: float = 615.0
    cx: float = 319.5
    cy: float = 239.5
    # joints
    joint_mode: str = "uniform"
    working_poses: tuple[tuple[float, ...], ...] = ()  # empty: the middle of the limits
    working_spread_rad: float = 0.3
    # camera around the base (base frame: z up)
    distance_range_m: tuple[float, float] = (1.2, 2.2)
    elevation_range_deg: tuple[float, float] = (-5.0, 50.0)
    azimuth_range_deg: tuple[float, float] = (-180.0, 180.0)
    roll_range_deg: tuple[float, float] = (-10.0, 10.0)
    look_at_jitter_m: float = 0.1
    min_keypoints_in_frame: int = 4
    # geometry
    mesh_kind: str = "collision"
    max_faces: int | None = None  # per mesh (decimation), visual meshes only need it
    # robot colour: grey level in the range, plus a tint of saturation up to robot_tint
    robot_gray_range: tuple[float, float] = (0.45, 0.95)
    robot_tint: float = 0.25
    # kinematic prior (KinematicErrorModel)
    sigma_q: float = 0.005
    sigma_R_deg: float = 0.5
    sigma_t_m: float = 0.005
    # lights / background / distractors: RandomizationConfig fields (its defaults otherwise)
    scene: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"RobotGenerateConfig.{name}: {why}")

        if self.joint_mode not in JOINT_MODES:
            raise bad("joint_mode", f"must be one of {JOINT_MODES}")
        if self.mesh_kind not in MESH_KINDS:
            raise bad("mesh_kind", f"must be one of {MESH_KINDS}")
        for name in ("distance_range_m", "elevation_range_deg", "azimuth_range_deg", "roll_range_deg"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise bad(name, f"lower bound {lo} above upper bound {hi}")
        if self.distance_range_m[0] <= 0:
            raise bad("distance_range_m", "must be > 0")
        if self.elevation_range_deg[0] < -89 or self.elevation_range_deg[1] > 89:
            raise bad("elevation_range_deg", "must lie in [-89, 89]")
        if min(self.sigma_q, self.sigma_R_deg, self.sigma_t_m, self.working_spread_rad) < 0:
            raise bad("sigma_q", "spreads and sigmas must be >= 0")
        if self.max_faces is not None and self.max_faces < 4:
            raise bad("max_faces", "must be >= 4")
        self.scene_config()  # validates the scene part

    def scene_config(self) -> RandomizationConfig:
        """The object pipeline's config for lights, background and extras, at this image size and K."""
        base = {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy}
        base.update({"cx": self.cx, "cy": self.cy})
        d = {**self.scene, **base}
        return RandomizationConfig.from_json(json_ready(d))

    def K(self) -> np.ndarray:
        return intrinsics(self.fx, self.fy, self.cx, self.cy)

    def error_model(self):
        from keyloc.convert.robot import KinematicErrorModel

        return KinematicErrorModel(self.sigma_q, math.radians(self.sigma_R_deg), self.sigma_t_m)

    @classmethod
    def from_json(cls, d: dict) -> RobotGenerateConfig:
        cls.check_fields(d)
        kw = {}
        for k, v in d.items():
            if k == "working_poses":
                v = tuple(tuple(float(x) for x in p) for p in v)
            elif isinstance(v, list):
                v = tuple(v)
            kw[k] = v
        return cls(**kw)


@dataclass
class RobotFrameParams(SceneParams):
    seed: int
    index: int
    width: int
    height: int
    K: list[list[float]]
    joint_names: list[str]
    q: list[float]
    R: list[list[float]]  # T_cam_base
    t: list[float]
    camera: dict  # distance_m, elevation_deg, azimuth_deg, roll_deg, target_m, tries
    robot_color: list[float]
    lights: list[LightParams]
    ambient: list[float]
    background: BackgroundParams
    extras: list[ExtraObjectParams]
    q_measured: list[float]
    prior_R: list[list[float]]
    prior_t: list[float]
    prior_error: dict  # dtheta_rad, dt_m, dq_rad


# ---------------------------------------------------------------------------------------------------------
# sampling


def finite_limits(robot) -> tuple[np.ndarray, np.ndarray]:
    """Joint limits with continuous joints bounded to [-pi, pi]."""
    lo = np.where(np.isfinite(robot.lower), robot.lower, -np.pi)
    hi = np.where(np.isfinite(robot.upper), robot.upper, np.pi)
    return lo, hi


def sample_joints(config: RobotGenerateConfig, robot, rng: np.random.Generator) -> np.ndarray:
    """q uniform within the limits, or near a working pose (see the module doc)."""
    lo, hi = finite_limits(robot)
    if config.joint_mode == "uniform":
        return rng.uniform(lo, hi)
    poses = config.working_poses or (tuple(0.5 * (lo + hi)),)
    p = np.asarray(poses[int(rng.integers(len(poses)))], np.float64)
    if p.shape != lo.shape:
        raise ValueError(
            f"RobotGenerateConfig.working_poses: a pose has {p.size} values, the robot {lo.size}"
        )
    return np.clip(p + rng.normal(0.0, config.working_spread_rad, lo.shape), lo, hi)


def _uniform_in_ball(rng: np.random.Generator, r: float) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v) * r * float(rng.uniform()) ** (1.0 / 3.0)


def sample_camera(
    config: RobotGenerateConfig, rng: np.random.Generator, points_base: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, dict]:
    """T_cam_base = (R, t) looking at the keypoints (points_base [N,3], base frame); see the module doc."""
    box_c = 0.5 * (points_base.min(axis=0) + points_base.max(axis=0))
    up = np.array([0.0, 0.0, 1.0])
    tries = 0
    while tries < 20:
        tries += 1
        target = box_c + _uniform_in_ball(rng, config.look_at_jitter_m)
        d = float(rng.uniform(*config.distance_range_m))
        el = math.radians(float(rng.uniform(*config.elevation_range_deg)))
        az = math.radians(float(rng.uniform(*config.azimuth_range_deg)))
        roll = math.radians(float(rng.uniform(*config.roll_range_deg)))
        eye = target + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        R = rot_z(roll) @ look_rotation(target - eye, up)
        t = -R @ eye
        xc = points_base @ R.T + t
        uv = xc[:, :2] / xc[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
        inside = (xc[:, 2] > 0) & on_image(uv, config.width, config.height)
        if int(inside.sum()) >= min(config.min_keypoints_in_frame, len(points_base)):
            break
    info = {
        "distance_m": d,
        "elevation_deg": math.degrees(el),
        "azimuth_deg": math.degrees(az),
        "roll_deg": math.degrees(roll),
        "target_m": target.tolist(),
        "tries": tries,
    }
    return R, t, info


def sample_robot_frame(
    config: RobotGenerateConfig, robot, keypoints, seed: int, index: int
) -> RobotFrameParams:
    """All randomized values of frame `index` (draw order in the module doc). `keypoints`: LinkKeypoints."""
    from keyloc.convert.refine import so3_exp

    rng = frame_rng(seed, index)
    K = config.K()
    q = sample_joints(config, robot, rng)
    links = [k.link for k in keypoints]
    xyz = np.asarray([k.xyz for k in keypoints], np.float64).reshape(-1, 3)
    pts = robot.link_points(q, links, xyz)
    R, t, cam = sample_camera(config, rng, pts, K)
    sc = config.scene_config()
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    radius = max(float(np.linalg.norm(pts - centre, axis=1).max()), 0.1)
    c_cam = R @ centre + t
    gray = float(rng.uniform(*config.robot_gray_range))
    s = float(rng.uniform(0.0, config.robot_tint)) if config.robot_tint > 0 else 0.0
    color = np.clip(gray * ((1.0 - s) * np.ones(3) + s * rng.uniform(0.0, 1.0, 3)), 0.0, 1.0)
    lights = _sample_lights(sc, rng, c_cam, radius)
    a = float(rng.uniform(*sc.ambient_range))
    background = _sample_background(sc, rng)
    extras = _sample_extras(sc, rng, K, c_cam, radius)
    lo, hi = finite_limits(robot)
    dq = rng.normal(0.0, 1.0, q.shape) * config.error_model().joint_sigmas(q.size)
    q_meas = np.clip(q + dq, lo, hi)
    dth = rng.normal(0.0, math.radians(config.sigma_R_deg), 3)
    dt = rng.normal(0.0, config.sigma_t_m, 3)
    return RobotFrameParams(
        seed=int(seed),
        index=int(index),
        width=config.width,
        height=config.height,
        K=K.tolist(),
        joint_names=list(robot.joint_names),
        q=q.tolist(),
        R=R.tolist(),
        t=t.tolist(),
        camera=cam,
        robot_color=color.tolist(),
        lights=lights,
        ambient=[a, a, a],
        background=background,
        extras=extras,
        q_measured=q_meas.tolist(),
        prior_R=(so3_exp(dth) @ R).tolist(),
        prior_t=(t + dt).tolist(),
        prior_error={"dtheta_rad": dth.tolist(), "dt_m": dt.tolist(), "dq_rad": (q_meas - q).tolist()},
    )


# ---------------------------------------------------------------------------------------------------------
# rendering and ground truth


@dataclass
class RobotFrameGT:
    index: int
    rgb: np.ndarray
    depth: np.ndarray  # float32 metres
    instance: np.ndarray  # int32: 0 nothing, 1..n_link_objects robot link meshes, then extras
    link_of_object: list[str]  # robot objects' links, in instance order
    K: np.ndarray
    uv: np.ndarray  # [N,2]
    z_m: np.ndarray  # [N]
    vis: np.ndarray  # [N] codes
    prior_uv: np.ndarray  # [N,2]
    prior_cov: np.ndarray  # [N,2,2] px²
    prior_valid: np.ndarray  # [N] bool
    mask: np.ndarray  # bool: the whole robot's silhouette
    mask_visib: np.ndarray  # bool: what the camera sees of the robot
    params: RobotFrameParams


def colored_link_meshes(meshes: dict[str, list], color) -> dict[str, list]:
    """Copies of the link meshes with one vertex colour (RGB in [0, 1])."""
    import trimesh

    c = np.clip(np.rint(np.asarray(color, np.float64) * 255), 0, 255).astype(np.uint8)
    out = {}
    for link, items in meshes.items():
        new = []
        for m, T in items:
            mm = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces), process=False)
            mm.visual = trimesh.visual.ColorVisuals(
                mm, vertex_colors=np.tile([*c, 255], (len(mm.vertices), 1))
            )
            new.append((mm, T))
        out[link] = new
    return out


def render_robot_frame(
    renderer,
    params: RobotFrameParams,
    robot,
    meshes: dict[str, list],
    keypoints,
    model=None,
    *,
    background_dir: str | None = None,
    antialias: bool = False,
) -> RobotFrameGT:
    """Render `params` (renderer at the params' image size) and compute its ground truth (module doc).
    `model` is the KinematicErrorModel of the prior covariance (default: the convert module's default)."""
    from keyloc.camera import project
    from keyloc.control.backgrounds import render_background
    from keyloc.control.groundtruth import inside_image
    from keyloc.control.robot_frames import keypoint_visibility, robot_objects
    from keyloc.convert.robot import KinematicErrorModel, prior_with_covariance

    W, H = params.width, params.height
    K = np.asarray(params.K, np.float64)
    R, t = params.pose()
    q = np.asarray(params.q, np.float64)
    objects, owners = robot_objects(robot, q, colored_link_meshes(meshes, params.robot_color), R, t)
    n_robot = len(objects)
    objects += extra_objects(params)
    lights = frame_lights(params)
    bg = render_background(params.background, W, H, background_dir)
    res = renderer.render(
        objects, K, lights=lights, ambient=tuple(params.ambient), background=bg, antialias=antialias,
        width=W, height=H,
    )  # fmt: skip
    mask_visib = (res.instance >= 1) & (res.instance <= n_robot)
    mask = renderer.render_depth(objects[:n_robot], K) > 0 if len(objects) > n_robot else mask_visib

    links = [k.link for k in keypoints]
    xyz = np.asarray([k.xyz for k in keypoints], np.float64).reshape(-1, 3)
    pts = robot.link_points(q, links, xyz)
    uv, z = project(pts, K, R, t)
    uv = np.where(np.isfinite(uv), uv, 0.0)
    vis = keypoint_visibility(robot, links, uv, z, res.instance, owners)

    model = model or KinematicErrorModel()
    Rp, tp = params.prior_pose()
    qm = np.asarray(params.q_measured, np.float64)
    puv, pcov = prior_with_covariance(robot, qm, links, xyz, K, Rp, tp, model)
    pz = (robot.link_points(qm, links, xyz) @ Rp.T + tp)[:, 2]
    pvalid = (pz > 0) & inside_image(puv, W, H)
    return RobotFrameGT(
        index=params.index,
        rgb=res.rgb,
        depth=res.depth,
        instance=res.instance,
        link_of_object=owners,
        K=K,
        uv=uv,
        z_m=z,
        vis=vis,
        prior_uv=np.where(np.isfinite(puv), puv, 0.0),
        prior_cov=pcov,
        prior_valid=pvalid,
        mask=mask,
        mask_visib=mask_visib,
        params=params,
    )


def to_frame_gt(gt: RobotFrameGT, obj_id: int = ROBOT_OBJ_ID):
    """The BOP writer's FrameGT: one instance, the robot, posed at T_cam_base (its model is the base frame)."""
    from keyloc.control.groundtruth import FrameGT, InstanceGT, bbox_from_mask

    R, t = gt.params.pose()
    n_all = int(gt.mask.sum())
    n_vis = int(gt.mask_visib.sum())
    inst = InstanceGT(
        obj_id=obj_id,
        R=R,
        t=t,
        mask=gt.mask,
        mask_visib=gt.mask_visib,
        bbox_obj=bbox_from_mask(gt.mask),  # in-image part (not bop_toolkit's 3x canvas: the arm is large)
        bbox_visib=bbox_from_mask(gt.mask_visib),
        px_count_all=n_all,
        px_count_valid=n_all,
        px_count_visib=n_vis,
        visib_fract=n_vis / n_all if n_all else 0.0,
        uv=gt.uv,
        z_m=gt.z_m,
        vis=gt.vis,
        # no scene_prior entry: a rigid reader would project the link-frame keypoints with it; the robot's
        # prior (joints and camera) lives in scene_joints.json
        prior_R=None,
        prior_t=None,
        prior_uv=gt.prior_uv,
        prior_valid=gt.prior_valid,
    )
    return FrameGT(gt.index, gt.rgb, gt.depth, gt.instance, gt.K, [inst], None)


def joints_record(gt: RobotFrameGT) -> dict:
    """The scene_joints.json entry of a frame (docs/guide/robots.md)."""
    p = gt.params
    return json_ready(
        {
            "names": p.joint_names,
            "positions": p.q,
            "measured": p.q_measured,
            "T_cam_base": {"R": p.R, "t": p.t},
            "T_cam_base_prior": {"R": p.prior_R, "t": p.prior_t},
            "prior_uv": gt.prior_uv,
            "prior_cov": gt.prior_cov,
            "prior_valid": gt.prior_valid,
        }
    )


# ---------------------------------------------------------------------------------------------------------
# datasets


@dataclass
class RobotModel:
    """What the BOP writer needs of a model: the robot's meshes at a reference pose, in the base frame."""

    mesh: object
    diameter: float


def reference_model(robot, meshes: dict[str, list], q) -> RobotModel:
    import trimesh

    T = robot.fk(q)
    parts = []
    for link, items in meshes.items():
        for m, Tm in items:
            mm = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces), process=False)
            mm.apply_transform(T[link] @ Tm)
            parts.append(mm)
    mesh = trimesh.util.concatenate(parts)
    v = np.asarray(mesh.vertices)
    hull = np.asarray(mesh.convex_hull.vertices) if len(v) > 4 else v
    d = np.linalg.norm(hull[:, None] - hull[None], axis=-1).max()
    return RobotModel(mesh, float(d))


def read_scene_joints(root: str | Path, split: str, scene_id: int) -> dict[int, dict]:
    """scene_joints.json of one scene: {im_id: {"names", "positions", "measured", "T_cam_base": {"R", "t"} (m),
    "T_cam_base_prior", "prior_uv", "prior_cov", "prior_valid"}} with arrays as numpy float64/bool."""
    p = Path(root) / split / f"{scene_id:06d}" / JOINTS_FILE
    d = json.loads(p.read_text())
    out = {}
    for k, e in d.items():
        out[int(k)] = {
            "names": list(e["names"]),
            "positions": np.asarray(e["positions"], np.float64),
            "measured": np.asarray(e["measured"], np.float64),
            "T_cam_base": {"R": np.asarray(e["T_cam_base"]["R"]), "t": np.asarray(e["T_cam_base"]["t"])},
            "T_cam_base_prior": {
                "R": np.asarray(e["T_cam_base_prior"]["R"]),
                "t": np.asarray(e["T_cam_base_prior"]["t"]),
            },
            "prior_uv": np.asarray(e["prior_uv"], np.float64).reshape(-1, 2),
            "prior_cov": np.asarray(e["prior_cov"], np.float64).reshape(-1, 2, 2),
            "prior_valid": np.asarray(e["prior_valid"], bool),
        }
    return out


def _rebuild_joints(writer: DatasetWriter, scene_id: int) -> None:
    d = writer.scene_dir(scene_id)
    rec = d / JOINTS_RECORDS_DIR
    out = {}
    for name in sorted(os.listdir(rec)) if rec.is_dir() else []:
        if name.endswith(".json") and name[:6].isdigit() and (d / "keyloc_frames" / name).exists():
            out[str(int(name[:6]))] = json.loads((rec / name).read_text())
    atomic_write_json(d / JOINTS_FILE, out)


def _robot_manifest(
    robot,
    config: RobotGenerateConfig,
    kps: list,
    sha: str,
    identity: dict,
    ref_q: np.ndarray,
    n: int,
    seed: int,
    split: str,
) -> dict:
    """manifest.json of a robot dataset: identity, the robot and its error model, extensions, conventions."""
    from keyloc.control.generate import keyloc_version

    return {
        "format": "keyloc.dataset",
        "version": 1,
        "keyloc_version": keyloc_version(),
        "split": split,
        "n_frames": n,
        "frames_per_scene": FRAMES_PER_SCENE,
        "seed": int(seed),
        "identity": identity,
        "objects": {str(ROBOT_OBJ_ID): {"keypoints": f"keypoints/obj_{ROBOT_OBJ_ID:06d}.json"}},
        "robot": {
            "urdf": str(robot.urdf_path),
            "urdf_sha256": sha,
            "joint_names": list(robot.joint_names),
            "keypoint_links": [k.link for k in kps],
            "mesh_kind": config.mesh_kind,
            "max_faces": config.max_faces,
            "model_pose": {"names": list(robot.joint_names), "positions": ref_q.tolist()},
            "error_model": {
                "sigma_q_rad": config.sigma_q,
                "sigma_R_rad": math.radians(config.sigma_R_deg),
                "sigma_t_m": config.sigma_t_m,
            },
        },
        "extensions": {
            JOINTS_FILE: "per image: names, positions (rad; m for prismatic), measured, T_cam_base {R, t (m)}, "
            "T_cam_base_prior, prior_uv, prior_cov (px^2), prior_valid; see docs/guide/robots.md",
        },
        "conventions": {
            "camera": "OpenCV: x right, y down, z forward; pixel (u, v) = (column, row), integers at pixel centres",
            "pose": "scene_gt cam_R_m2c, cam_t_m2c = T_cam_base (the robot's model frame is its base link)",
            "models": "obj_000001.ply is the robot at manifest.robot.model_pose; each frame's shape is given "
            "by its joint angles in scene_joints.json",
            "vis": {
                "0": "outside the image",
                "1": "occluded by a non-robot object",
                "2": "self-occluded (a non-adjacent link covers the joint origin)",
                "3": "visible (its own link, an adjacent link or nothing at its pixel)",
            },
        },
        "units": {"scene_gt": "mm", "models": "mm", "scene_kp.z_m": "m",
                  "keypoints": "m, link frames", JOINTS_FILE: "rad, m, px"},
        "depth_scale": DEPTH_SCALE,
    }  # fmt: skip


def _render_robot_frames(
    renderer,
    writer: DatasetWriter,
    pending: list[int],
    config: RobotGenerateConfig,
    robot,
    meshes: dict[str, list],
    kps: list,
    seed: int,
    antialias: bool,
) -> None:
    """Render the pending frames with `renderer` and write them, each one's joints record before its frame
    record."""
    model = config.error_model()
    bg_dir = config.scene_config().background_dir
    for i in pending:
        params = sample_robot_frame(config, robot, kps, seed, i)
        gt = render_robot_frame(
            renderer, params, robot, meshes, kps, model, background_dir=bg_dir, antialias=antialias
        )
        s, im = scene_and_image(i)
        # the joints record first: a finished frame (its keyloc_frames record) always has one
        atomic_write_json(writer.scene_dir(s) / JOINTS_RECORDS_DIR / f"{im:06d}.json", joints_record(gt))
        writer.write_frame(i, to_frame_gt(gt), params.to_json())


def generate_robot_dataset(
    urdf: str | Path,
    n: int,
    out: str | Path,
    *,
    seed: int = 0,
    config: RobotGenerateConfig | None = None,
    tip: str | None = None,
    split: str = "train",
    antialias: bool = False,
) -> dict:
    """Write n frames of a randomized robot dataset to `out` (BOP layout + keyloc extension, module doc).

    Keypoints: the distinct joint origins from the base to `tip` (default: the last link of the longest chain;
    for the Panda pass "panda_hand" to get DREAM's set). A rerun renders only frames without a record
    (resumable like `keyloc generate`); a rerun with another seed or config is refused.
    """
    from keyloc.control.generate import GenerateError, set_thread_env
    from keyloc.generate.robot_keypoints import (
        chain_links,
        joint_origin_keypoints,
        keypoint_set,
        urdf_sha256,
    )
    from keyloc.render.renderer import Renderer
    from keyloc.robot import load_robot

    set_thread_env()
    config = config or RobotGenerateConfig()
    robot = load_robot(urdf)
    if tip is None:
        tip = max(robot.links, key=lambda link: len(chain_links(robot, link)))
    kps = joint_origin_keypoints(robot, tip)
    sha = urdf_sha256(robot.urdf_path)
    ks_json = keypoint_set(robot, kps, sha).to_json()
    meshes = robot.link_meshes(config.mesh_kind, config.max_faces)
    out = Path(out)
    identity = {"seed": int(seed), "config": config.to_json(), "urdf_sha256": sha, "tip": tip, "split": split}
    man_path = out / "manifest.json"
    if man_path.exists():
        old = json.loads(man_path.read_text())
        if old.get("identity") != identity:
            raise GenerateError(f"{out} holds a different dataset; choose another --out or delete it")
        n = max(n, int(old.get("n_frames", 0)))
    lo, hi = finite_limits(robot)
    ref_q = np.clip(np.zeros(len(lo)), lo, hi)
    manifest = _robot_manifest(robot, config, kps, sha, identity, ref_q, n, seed, split)
    camera = {"cx": config.cx, "cy": config.cy, "fx": config.fx, "fy": config.fy}
    camera.update({"width": config.width, "height": config.height, "depth_scale": DEPTH_SCALE})
    writer = DatasetWriter(out, split)
    writer.write_static({ROBOT_OBJ_ID: reference_model(robot, meshes, ref_q)}, {ROBOT_OBJ_ID: ks_json}, manifest,
                        camera)  # fmt: skip
    done = writer.finished_indices()
    pending = [i for i in range(n) if i not in done]
    scenes = sorted({scene_and_image(i)[0] for i in range(n)})
    with Renderer(config.width, config.height) as r:
        _render_robot_frames(r, writer, pending, config, robot, meshes, kps, seed, antialias)
    for s in scenes:
        writer.rebuild_scene(s)
        _rebuild_joints(writer, s)
    return {"out": str(out), "n_frames": n, "rendered": len(pending), "scenes": scenes, "tip": tip}


def main(argv: list[str] | None = None) -> int:
    """python -m keyloc.control.robot_generate --urdf panda.urdf --tip panda_hand -n 100 --out DIR"""
    import argparse

    ap = argparse.ArgumentParser(description="Render a randomized robot dataset (BOP + scene_joints.json).")
    ap.add_argument("--urdf", required=True)
    ap.add_argument("--tip", default=None, help="last link of the keypoint chain (Panda: panda_hand)")
    ap.add_argument("-n", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default=None, help="JSON file with RobotGenerateConfig fields")
    ap.add_argument("--split", default="train")
    args = ap.parse_args(argv)
    cfg = RobotGenerateConfig.from_json(json.loads(Path(args.config).read_text())) if args.config else None
    res = generate_robot_dataset(args.urdf, args.n, args.out, seed=args.seed, config=cfg, tip=args.tip,
                                 split=args.split)  # fmt: skip
    print(
        f"wrote {res['out']} ({res['n_frames']} frames, {res['rendered']} rendered, keypoints to {res['tip']})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
