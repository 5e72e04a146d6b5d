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

from scene_server.convert.refine import project_with_jacobian, so3_exp
from scene_server.robot import Robot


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
    from scene_server.convert.pnp import solve_pnp

    x = keypoints_in_base(robot, np.asarray(q, float), links, xyz_link)
    return solve_pnp(x, np.asarray(uv, float), K, method=method, refine=refine, cov=cov)
