"""Convert for robots: the kinematic prior, camera-to-base pose by PnP (DREAM's task), and FK-fused keypoints.

The forward kinematics (FK) of the measured joint angles is treated as an erroneous sensor (PK-ROKED):
- joint-encoder noise, σ_q per joint (radians; metres for prismatic joints), independent;
- a base-to-camera calibration error: a rotation δθ (rad, per axis σ_R) applied on the left in the camera frame
  and a translation δt (m, per axis σ_t), R ← exp([δθ]×)·R, t ← t + δt: the convention of the pose cov6.
Its keypoints become `prior_uv` for the NN service, with a 2x2 covariance each from first-order propagation
(or from sampling, N = 200, as a check).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from keyloc.convert.refine import project_with_jacobian, so3_exp
from keyloc.robot import Robot


@dataclass(frozen=True)
class KinematicErrorModel:
    sigma_q: float | tuple[float, ...] = 0.005  # rad (about 0.3 degrees) per joint
    sigma_R: float = np.deg2rad(0.5)  # rad per axis, base-to-camera rotation
    sigma_t: float = 0.005  # m per axis, base-to-camera translation

    def joint_sigmas(self, n: int) -> np.ndarray:
        s = np.broadcast_to(np.asarray(self.sigma_q, dtype=np.float64), (n,))
        return s.copy()


def keypoints_in_base(robot: Robot, q: np.ndarray, links: list[str], xyz_link: np.ndarray) -> np.ndarray:
    return robot.link_points(q, links, np.asarray(xyz_link, dtype=np.float64).reshape(-1, 3))


def project_keypoints(
    robot: Robot, q, links: list[str], xyz_link: np.ndarray, K: np.ndarray, R_cb: np.ndarray, t_cb: np.ndarray
) -> np.ndarray:
    """Pixel positions [N,2] of link keypoints under joint vector q and camera pose T_cam_base = (R_cb, t_cb)."""
    x = keypoints_in_base(robot, q, links, xyz_link)
    uv, _ = project_with_jacobian(x, R_cb, t_cb, K)
    return uv


def prior_with_covariance(
    robot: Robot,
    q,
    links: list[str],
    xyz_link: np.ndarray,
    K: np.ndarray,
    R_cb: np.ndarray,
    t_cb: np.ndarray,
    model: KinematicErrorModel,
    h: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """The FK prior: uv [N,2] and first-order covariances [N,2,2] in px².

    Σᵢ = J_q,i·diag(σ_q²)·J_q,iᵀ + J_cam,i·diag(σ_R², σ_R², σ_R², σ_t², σ_t², σ_t²)·J_cam,iᵀ, with J_q by central
    differences of FK and J_cam the exact projection Jacobian with respect to (δθ, δt).
    """
    q = np.asarray(q, dtype=np.float64)
    x = keypoints_in_base(robot, q, links, xyz_link)
    uv, J_cam = project_with_jacobian(x, R_cb, t_cb, K)
    n, m = len(links), q.size
    J_q = np.zeros((n, 2, m))
    for j in range(m):
        dq = np.zeros(m)
        dq[j] = h
        up = project_keypoints(robot, q + dq, links, xyz_link, K, R_cb, t_cb)
        dn = project_keypoints(robot, q - dq, links, xyz_link, K, R_cb, t_cb)
        J_q[:, :, j] = (up - dn) / (2 * h)
    Sq = np.diag(model.joint_sigmas(m) ** 2)
    Sc = np.diag([model.sigma_R**2] * 3 + [model.sigma_t**2] * 3)
    cov = np.einsum("nij,jk,nlk->nil", J_q, Sq, J_q) + np.einsum("nij,jk,nlk->nil", J_cam, Sc, J_cam)
    return uv, cov


def prior_by_sampling(
    robot: Robot,
    q,
    links: list[str],
    xyz_link: np.ndarray,
    K: np.ndarray,
    R_cb: np.ndarray,
    t_cb: np.ndarray,
    model: KinematicErrorModel,
    n: int = 200,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """The same prior by sampling the error model n times: sample mean [N,2] and covariance [N,2,2]."""
    rng = np.random.default_rng(seed)
    q = np.asarray(q, dtype=np.float64)
    sig = model.joint_sigmas(q.size)
    samples = []
    for _ in range(n):
        dq = rng.normal(0, sig)
        dth = rng.normal(0, model.sigma_R, 3)
        dt = rng.normal(0, model.sigma_t, 3)
        R = so3_exp(dth) @ R_cb  # the cov6 convention: R <- exp([δθ]x)·R, t <- t + δt
        t = np.asarray(t_cb, float) + dt
        samples.append(project_keypoints(robot, q + dq, links, xyz_link, K, R, t))
    s = np.stack(samples)  # [n, N, 2]
    mean = s.mean(axis=0)
    d = s - mean
    return mean, np.einsum("sni,snj->nij", d, d) / (n - 1)


def fuse(uv_prior: np.ndarray, cov_prior: np.ndarray, uv_det: np.ndarray, cov_det: np.ndarray):
    """Per keypoint Gaussian product of the FK prior and the detection:
    Σ_f = (Σ_p⁻¹ + Σ_d⁻¹)⁻¹,  μ_f = Σ_f·(Σ_p⁻¹·μ_p + Σ_d⁻¹·μ_d).

    It treats keypoints as independent, which they are not: the joint-angle and calibration errors move all of
    a robot's prior keypoints together, so the fused covariances are optimistic where several are fused at once.
    """
    Ip = np.linalg.inv(cov_prior)
    Id = np.linalg.inv(cov_det)
    cov = np.linalg.inv(Ip + Id)
    mean = np.einsum(
        "nij,nj->ni", cov, np.einsum("nij,nj->ni", Ip, uv_prior) + np.einsum("nij,nj->ni", Id, uv_det)
    )
    return mean, cov


def camera_to_base(
    robot: Robot,
    q,
    links: list[str],
    xyz_link: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    cov: np.ndarray | None = None,
    method: str = "sqpnp",
    refine: str | None = None,
):
    """DREAM's task: T_cam_base from the detected 2D keypoints and their FK positions in the base frame.

    Returns the Convert flow's PnPResult (R, t, cov6, ...). With `cov` and refine="weighted", cov6 is the
    Mahalanobis-refined pose's covariance; a nearly collinear arm gives a large one rather than false confidence.
    """
    from keyloc.convert.pnp import solve_pnp

    x = keypoints_in_base(robot, np.asarray(q, float), links, xyz_link)
    return solve_pnp(x, np.asarray(uv, float), K, method=method, refine=refine, cov=cov)


# ------------------------------------------------------------------------------------ priors over the protocol


def _links_xyz(keypoint_set) -> tuple[list[str], np.ndarray]:
    """(links, xyz [N,3] in each link's frame) from a KeypointSet (keypoints with .link/.xyz) or a list of
    LinkKeypoint."""
    kps = getattr(keypoint_set, "keypoints", keypoint_set)
    links = [k.link for k in kps]
    if any(not link for link in links):
        raise ValueError("keypoints: every robot keypoint needs a link")
    return links, np.asarray([k.xyz for k in kps], dtype=np.float64).reshape(-1, 3)


def joints_from_prior(prior_doc: dict, robot: Robot) -> np.ndarray:
    """The joint vector (robot.joint_names order) of a `{"type": "joints", "names": [...], "positions": [...]}`
    prior, checked: names known and complete, one finite position each, within limits (+/- 0.01 rad, then
    clipped). `names` may be omitted, and then the positions are in robot.joint_names order.
    Raises ValueError naming the field and the joint."""
    if not isinstance(prior_doc, dict) or prior_doc.get("type") != "joints":
        raise ValueError('prior: a joint-angle prior has "type": "joints"')
    pos = prior_doc.get("positions")
    if not isinstance(pos, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in pos
    ):
        raise ValueError("positions: must be a list of numbers (radians; metres for prismatic joints)")
    names = prior_doc.get("names")
    if names is None:
        return robot.check_q(np.asarray(pos, dtype=np.float64), field="positions")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ValueError("names: must be a list of joint names")
    if len(names) != len(pos):
        raise ValueError(f"positions: {len(pos)} values for {len(names)} names")
    unknown = [n for n in names if n not in robot.joint_names]
    if unknown:
        raise ValueError(f"names: unknown joint {unknown[0]!r}; the robot's joints are {robot.joint_names}")
    if len(set(names)) != len(names):
        raise ValueError("names: a joint is listed twice")
    missing = [n for n in robot.joint_names if n not in names]
    if missing:
        raise ValueError(
            f"positions: expected {len(robot.joint_names)} values {robot.joint_names}, missing {missing}"
        )
    by_name = dict(zip(names, pos))
    return robot.check_q(np.asarray([by_name[n] for n in robot.joint_names], dtype=np.float64), "positions")


def read_T_cam_base(*docs: dict | None) -> tuple[np.ndarray, np.ndarray]:
    """T_cam_base = (R, t) from the first document (joints prior, then camera JSON) that carries
    `"T_cam_base": {"R": [[3x3]], "t": [x, y, z]}` (metres; x_cam = R·x_base + t). R must be a rotation
    (RᵀR = I and det R = 1 to 1e-6). Raises ValueError naming T_cam_base when none has it or it is malformed."""
    for d in docs:
        if isinstance(d, dict) and d.get("T_cam_base") is not None:
            T = d["T_cam_base"]
            if not isinstance(T, dict) or "R" not in T or "t" not in T:
                raise ValueError('T_cam_base: must be {"R": [[3x3]], "t": [x, y, z]} (metres)')
            try:
                R = np.asarray(T["R"], dtype=np.float64)
                t = np.asarray(T["t"], dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError("T_cam_base: R and t must be numbers") from None
            if R.shape != (3, 3) or t.shape != (3,):
                raise ValueError(f"T_cam_base: R must be 3x3 and t 3 long, got {R.shape} and {t.shape}")
            if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
                raise ValueError("T_cam_base: must be finite")
            if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6:
                raise ValueError("T_cam_base.R: not a rotation matrix (R^T R = I, det R = 1)")
            return R, t
    raise ValueError(
        'T_cam_base: a joint-angle prior needs the camera-to-base pose, as "T_cam_base": {"R": [[...]], "t": [...]}'
        " (metres) in the prior file or the camera JSON"
    )


def error_model_from(doc: dict | None, default: KinematicErrorModel | None = None) -> KinematicErrorModel:
    """An optional `"error_model": {"sigma_q": rad or [per joint], "sigma_R": rad, "sigma_t": m}` in a prior file."""
    base = default or KinematicErrorModel()
    e = (doc or {}).get("error_model")
    if e is None:
        return base
    if not isinstance(e, dict) or set(e) - {"sigma_q", "sigma_R", "sigma_t"}:
        raise ValueError("error_model: only sigma_q, sigma_R, sigma_t are known")
    sq = e.get("sigma_q", base.sigma_q)
    sq = tuple(float(v) for v in sq) if isinstance(sq, list) else float(sq)
    sR, st = float(e.get("sigma_R", base.sigma_R)), float(e.get("sigma_t", base.sigma_t))
    if min(np.min(sq), sR, st) < 0 or not np.all(np.isfinite([np.min(sq), sR, st])):
        raise ValueError("error_model: sigmas must be finite and >= 0")
    return KinematicErrorModel(sigma_q=sq, sigma_R=sR, sigma_t=st)


def prior_from_joints(
    prior_doc: dict,
    robot: Robot,
    keypoint_set,
    K: np.ndarray,
    R_cb: np.ndarray,
    t_cb: np.ndarray,
    model: KinematicErrorModel | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`--prior joints.json` → (prior_uv [K,2] px, prior_valid [K] bool, prior_cov [K,2,2] px²).

    The joint vector is checked (joints_from_prior: wrong length, unknown names, NaN, beyond a limit by more than
    0.01 rad are ValueErrors naming the joint); FK places each link keypoint in the base frame, T_cam_base =
    (R_cb, t_cb) and the pinhole K project it, and the covariance is the first-order propagation of `model`
    (prior_with_covariance). prior_valid is False for keypoints behind the camera (their uv is set to 0).
    """
    q = joints_from_prior(prior_doc, robot)
    links, xyz = _links_xyz(keypoint_set)
    K = np.asarray(K, dtype=np.float64)
    R_cb, t_cb = np.asarray(R_cb, np.float64), np.asarray(t_cb, np.float64).ravel()
    uv, cov = prior_with_covariance(robot, q, links, xyz, K, R_cb, t_cb, model or KinematicErrorModel())
    z = (keypoints_in_base(robot, q, links, xyz) @ R_cb.T + t_cb)[:, 2]
    valid = (z > 0) & np.all(np.isfinite(uv), axis=1)
    return np.where(valid[:, None], uv, 0.0), valid, cov


@dataclass
class RobotInputs:
    """What `keyloc predict` needs for a robot: the robot, its link keypoints, the checked joint vector, the
    keypoints' FK positions in the base frame (PnP against them gives T_cam_base), and, when T_cam_base is known,
    the FK prior with its covariances."""

    robot: Robot
    keypoints: list  # LinkKeypoint
    names: list[str]
    sha256: str  # the keypoint set's canonical hash (what checkpoints store)
    q: np.ndarray
    xyz_base: np.ndarray  # [K,3] m
    T_cam_base: tuple[np.ndarray, np.ndarray] | None
    model: KinematicErrorModel
    prior_uv: np.ndarray | None = None
    prior_valid: np.ndarray | None = None
    prior_cov: np.ndarray | None = None


def robot_inputs(prior_path, keypoints_path, K: np.ndarray, camera_path=None) -> RobotInputs:
    """Read `--prior joints.json`, the robot keypoint file (its mesh.path is the URDF, relative paths resolved
    against the current folder, then the file's folder) and, optionally, T_cam_base (prior file first, then the
    camera JSON at camera_path). Without T_cam_base there is no prior (a ROKED/DREAM run), but the joints still
    give the FK positions for camera_to_base. Raises ValueError naming the field on any bad input."""
    import json
    from pathlib import Path

    from keyloc.generate.robot_keypoints import load_link_keypoints
    from keyloc.robot import load_robot

    try:
        doc = json.loads(Path(prior_path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{prior_path}: cannot read the prior: {e}") from None
    cam = None
    if camera_path is not None:
        try:
            cam = json.loads(Path(camera_path).read_text())
        except (OSError, ValueError):
            cam = None  # a YAML/XML camera file carries no T_cam_base
    ks, kps = load_link_keypoints(keypoints_path)
    urdf = Path(ks.mesh.path)
    if not urdf.is_absolute() and not urdf.exists():
        urdf = Path(keypoints_path).parent / urdf
    robot = load_robot(urdf)
    q = joints_from_prior(doc, robot)
    links, xyz = _links_xyz(kps)
    model = error_model_from(doc)
    out = RobotInputs(robot, kps, [k.name for k in kps], ks.sha256, q, keypoints_in_base(robot, q, links, xyz),
                      None, model)  # fmt: skip
    has_T = any(isinstance(d, dict) and d.get("T_cam_base") is not None for d in (doc, cam))
    if has_T:
        R_cb, t_cb = read_T_cam_base(doc, cam)
        out.T_cam_base = (R_cb, t_cb)
        out.prior_uv, out.prior_valid, out.prior_cov = prior_from_joints(
            doc, robot, kps, K, R_cb, t_cb, model
        )
    return out


def fused_keypoints(names: list[str], prior_uv, prior_cov, prior_valid, uv_det, cov_det) -> list[dict]:
    """The `fused` list of a robot predict result: per keypoint {"name", "uv", "cov" (px²)}, the Gaussian product
    of the FK prior and the detection (fuse; keypoints treated as independent), the detection alone where the
    prior is invalid."""
    uv_det, cov_det = np.asarray(uv_det, np.float64), np.asarray(cov_det, np.float64)
    uv, cov = fuse(np.asarray(prior_uv, np.float64), np.asarray(prior_cov, np.float64), uv_det, cov_det)
    ok = np.asarray(prior_valid, bool)
    uv, cov = np.where(ok[:, None], uv, uv_det), np.where(ok[:, None, None], cov, cov_det)
    return [{"name": n, "uv": uv[i].tolist(), "cov": cov[i].tolist()} for i, n in enumerate(names)]


def joints_prior_from_files(prior_path, keypoints_path, K: np.ndarray, camera_path=None):
    """robot_inputs, requiring T_cam_base: (prior_uv, prior_valid, prior_cov, robot, link_keypoints,
    (R_cb, t_cb), q)."""
    r = robot_inputs(prior_path, keypoints_path, K, camera_path)
    if r.T_cam_base is None:
        read_T_cam_base()  # raises the ValueError that says where T_cam_base goes
    return r.prior_uv, r.prior_valid, r.prior_cov, r.robot, r.keypoints, r.T_cam_base, r.q
