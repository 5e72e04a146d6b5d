"""Covariance-weighted pose refinement and the 6x6 pose covariance.

Pose convention (docs/formats.md): T_cam_model = (R, t), x_cam = R·x + t. A pose perturbation is the 6-vector
δ = (δθ, δt), δθ a rotation vector in radians applied on the LEFT in the camera frame, δt in metres:

    R ← exp([δθ]×)·R,    t ← t + δt.

Every covariance here (`cov6`) is the covariance of that δ, ordered (δθ, δt).

Weighted refinement minimises the Mahalanobis reprojection error

    E(R, t) = Σᵢ eᵢᵀ Σᵢ⁻¹ eᵢ,    eᵢ = uvᵢ − π(K, dist, R·xᵢ + t)

with each keypoint's 2x2 pixel covariance Σᵢ. The residuals are whitened with the Cholesky factor Lᵢ of
Σᵢ⁻¹ = Lᵢ·Lᵢᵀ (rᵢ = Lᵢᵀ·eᵢ, so ‖rᵢ‖² = eᵢᵀΣᵢ⁻¹eᵢ) and handed to scipy.optimize.least_squares with an
analytic Jacobian. At the optimum, with the whitened Jacobian J of r with respect to δ (taken at δ = 0 about
the final pose), the Gauss-Newton pose covariance is cov6 = (JᵀJ)⁻¹: the Σᵢ are absolute (px²), so no
residual variance factor enters.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares


def skew(v: np.ndarray) -> np.ndarray:
    """[v]×, the 3x3 matrix with [v]×·w = v × w."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """exp([φ]×): the rotation by |φ| radians about φ/|φ| (Rodrigues' formula)."""
    R, _ = cv2.Rodrigues(np.asarray(phi, dtype=np.float64).reshape(3, 1))
    return R


def so3_log(R: np.ndarray) -> np.ndarray:
    """The rotation vector φ with exp([φ]×) = R, |φ| in [0, π]."""
    r, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return r.ravel()


def left_jacobian(phi: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian J_l(φ) = I + (1 − cos θ)/θ²·[φ]× + (θ − sin θ)/θ³·[φ]×², θ = |φ|.

    exp([φ + ε]×) ≈ exp([J_l(φ)·ε]×)·exp([φ]×) for small ε.
    """
    theta = float(np.linalg.norm(phi))
    Phi = skew(phi)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * Phi
    return (
        np.eye(3) + (1.0 - np.cos(theta)) / theta**2 * Phi + (theta - np.sin(theta)) / theta**3 * (Phi @ Phi)
    )


def pose_delta(R: np.ndarray, t: np.ndarray, R_ref: np.ndarray, t_ref: np.ndarray) -> np.ndarray:
    """δ = (δθ, δt) with R = exp([δθ]×)·R_ref and t = t_ref + δt: the error of (R, t) about (R_ref, t_ref)."""
    return np.concatenate(
        [so3_log(R @ R_ref.T), np.asarray(t, float).ravel() - np.asarray(t_ref, float).ravel()]
    )


def nees(R: np.ndarray, t: np.ndarray, R_true: np.ndarray, t_true: np.ndarray, cov6: np.ndarray) -> float:
    """Normalised estimation error squared δᵀ·cov6⁻¹·δ, δ = pose_delta(estimate, truth); χ²₆ if consistent."""
    d = pose_delta(R, t, R_true, t_true)
    return float(d @ np.linalg.solve(cov6, d))


def project_with_jacobian(
    xyz: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel projections uv [N,2] of model points xyz [N,3] and their Jacobian [N,2,6] with respect to δ.

    x_cam = R·x + t; under δ, x_cam ← exp([δθ]×)·R·x + t + δt, so ∂x_cam/∂δθ = −[R·x]× and ∂x_cam/∂δt = I at
    δ = 0. ∂uv/∂x_cam (distortion included) is read from cv2.projectPoints applied to the camera-frame points
    with a zero pose: there its Jacobian with respect to tvec is exactly ∂uv/∂x_cam.
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    Rx = xyz @ R.T
    xc = Rx + np.asarray(t, dtype=np.float64).ravel()
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    uv, jac = cv2.projectPoints(xc.reshape(-1, 1, 3), np.zeros((3, 1)), np.zeros((3, 1)), K, d)
    uv = uv.reshape(-1, 2)
    dpdx = jac[:, 3:6].reshape(-1, 2, 3)  # rows 2i, 2i+1 -> point i
    J = np.empty((xyz.shape[0], 2, 6))
    # −[a]×·…: (∂uv/∂x)·(−[Rx]×) = (∂uv/∂x) × ... written as a cross product per row: −row·[a]× = (a × row)ᵀ
    J[:, :, :3] = np.cross(Rx[:, None, :], dpdx)
    J[:, :, 3:] = dpdx
    return uv, J


def whitening_factors(cov: np.ndarray) -> np.ndarray:
    """Lᵢᵀ for each 2x2 covariance Σᵢ, with Σᵢ⁻¹ = Lᵢ·Lᵢᵀ (Cholesky), so that rᵢ = Lᵢᵀ·eᵢ is white.

    Raises ValueError when a Σᵢ is not symmetric positive definite.
    """
    cov = np.asarray(cov, dtype=np.float64).reshape(-1, 2, 2)
    if not np.allclose(cov, np.transpose(cov, (0, 2, 1)), rtol=1e-9, atol=1e-12):
        raise ValueError("covariances must be symmetric")
    try:
        info = np.linalg.inv(cov)
        L = np.linalg.cholesky(0.5 * (info + np.transpose(info, (0, 2, 1))))
    except np.linalg.LinAlgError:
        raise ValueError("covariances must be positive definite") from None
    return np.transpose(L, (0, 2, 1))


@dataclass
class WeightedRefineResult:
    R: np.ndarray
    t: np.ndarray
    cov6: np.ndarray  # (JᵀJ)⁻¹ in whitened units, ordered (δθ, δt)
    cost: float  # Σ eᵢᵀΣᵢ⁻¹eᵢ at the optimum
    nfev: int
    converged: bool


def refine_weighted(
    xyz: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    cov: np.ndarray,
    R0: np.ndarray,
    t0: np.ndarray,
    dist: np.ndarray | None = None,
    max_nfev: int = 100,
) -> WeightedRefineResult:
    """Minimise Σ eᵢᵀΣᵢ⁻¹eᵢ over the pose, starting from (R0, t0) (a PnP solution), and return cov6.

    The unknown is δ about the start pose, R = exp([δθ]×)·R0, t = t0 + δt; its exact Jacobian uses the SO(3)
    left Jacobian: ∂(exp([δθ + ε]×)·R0·x)/∂ε = −[R·x]×·J_l(δθ).
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    Lt = whitening_factors(cov)
    R0 = np.asarray(R0, dtype=np.float64)
    t0 = np.asarray(t0, dtype=np.float64).ravel()

    def pose(delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return so3_exp(delta[:3]) @ R0, t0 + delta[3:]

    def fun(delta: np.ndarray) -> np.ndarray:
        R, t = pose(delta)
        proj, _ = project_with_jacobian(xyz, R, t, K, dist)
        return np.einsum("nij,nj->ni", Lt, uv - proj).ravel()

    def jac(delta: np.ndarray) -> np.ndarray:
        R, t = pose(delta)
        _, J = project_with_jacobian(xyz, R, t, K, dist)
        J = J.copy()
        J[:, :, :3] = J[:, :, :3] @ left_jacobian(delta[:3])
        return -np.einsum("nij,njk->nik", Lt, J).reshape(-1, 6)

    sol = least_squares(fun, np.zeros(6), jac=jac, method="lm", max_nfev=max_nfev, xtol=1e-12, ftol=1e-12)
    R, t = pose(sol.x)
    cov6 = pose_covariance(xyz, uv, K, R, t, cov=cov, dist=dist, weighted=True)
    return WeightedRefineResult(
        R=R, t=t, cov6=cov6, cost=float(2.0 * sol.cost), nfev=int(sol.nfev), converged=bool(sol.status > 0)
    )


def pose_covariance(
    xyz: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    cov: np.ndarray | None = None,
    dist: np.ndarray | None = None,
    weighted: bool = True,
) -> np.ndarray | None:
    """First-order 6x6 covariance of a pose estimate (R, t), ordered (δθ, δt), from the Jacobian J = ∂uv/∂δ.

    - cov given, weighted=True (the estimate minimised Σ eᵀΣ⁻¹e): (J_wᵀJ_w)⁻¹ with J_w the whitened Jacobian.
    - cov given, weighted=False (the estimate minimised the plain Σ‖e‖², e.g. ITERATIVE or RefineLM): the
      sandwich (JᵀJ)⁻¹·JᵀΣJ·(JᵀJ)⁻¹, Σ block-diagonal of the Σᵢ: the true spread of that estimator.
    - cov None: σ̂²·(JᵀJ)⁻¹ with σ̂² = Σ‖eᵢ‖² / (2N − 6), isotropic pixel noise estimated from the residuals;
      None when 2N ≤ 6 (no residual degrees of freedom).
    Returns None when JᵀJ is singular (degenerate configuration).
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    proj, J = project_with_jacobian(xyz, R, t, K, dist)
    n = xyz.shape[0]
    try:
        if cov is not None and weighted:
            Jw = np.einsum("nij,njk->nik", whitening_factors(cov), J).reshape(-1, 6)
            out = np.linalg.inv(Jw.T @ Jw)
        elif cov is not None:
            Jf = J.reshape(-1, 6)
            A = np.linalg.inv(Jf.T @ Jf)
            middle = np.einsum("nia,nij,njb->ab", J, np.asarray(cov, dtype=np.float64).reshape(-1, 2, 2), J)
            out = A @ middle @ A
        else:
            if 2 * n <= 6:
                return None
            Jf = J.reshape(-1, 6)
            sigma2 = float(np.sum((uv - proj) ** 2)) / (2 * n - 6)
            out = sigma2 * np.linalg.inv(Jf.T @ Jf)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(out)):
        return None
    return 0.5 * (out + out.T)
