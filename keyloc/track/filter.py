"""A constant-velocity error-state Kalman filter on the pose T_cam_model, fed by keyloc's own 6x6 PnP covariance.

Parametrisation: the SAME as keyloc.convert.pnp's `cov6` (δθ, δt): a rotation vector applied on the left in the
camera frame and a translation offset, in radians and metres,

    R = exp([δθ]×)·R̂,   t = t̂ + δt.

State: the pose (R, t), the angular velocity ω (rad/s, camera frame, left: Ṙ = [ω]×·R) and the linear velocity
v (m/s, camera frame, ṫ = v). Error state δx = (δθ, δt, δω, δv) ∈ R¹², covariance P (12x12).

Predict over dt (constant velocity, white-noise acceleration of spectral densities q_rot rad²/s³, q_trans m²/s³):

    R⁺ = exp([ω dt]×)·R,   t⁺ = t + v dt,   ω⁺ = ω,   v⁺ = v
    F = [[Exp(ω dt), 0, J_l(ω dt)·dt, 0], [0, I, 0, I dt], [0, 0, I, 0], [0, 0, 0, I]]
    Q = per axis [[dt³/3, dt²/2], [dt²/2, dt]]·q (pose-velocity pairs)
    P⁺ = F P Fᵀ + Q

(Exp(ω dt) maps δθ through the rotation, J_l is SO(3)'s left Jacobian.) Update with a PnP pose (R_m, t_m) of
covariance C (cov6, times `cov_scale`):

    y = (log(R_m·R̂ᵀ), t_m − t̂),   H = [I₆ 0],   S = H P Hᵀ + C,   NIS = yᵀ S⁻¹ y
    K = P Hᵀ S⁻¹,   δx = K y,   R̂ ← exp([δθ]×)·R̂, t̂ ← t̂ + δt, ω̂ ← ω̂ + δω, v̂ ← v̂ + δv
    P ← (I − K H) P (I − K H)ᵀ + K C Kᵀ   (Joseph form)

A measurement whose NIS exceeds the χ²₆ quantile `gate_p` is rejected (`gate`). The consistency check of a
filtered pose against the truth is the NEES, e = (log(R·R̂ᵀ), t − t̂), NEES = eᵀ P₆⁻¹ e, whose mean over a
sequence is 6 (the dimension) for a consistent filter (`nees`, `nees_check`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri

from keyloc.convert.refine import left_jacobian, so3_exp
from keyloc.convert.refine import nees as pose_nees
from keyloc.convert.refine import pose_delta as pose_error

DOF = 6


# SO(3): keyloc.convert.refine owns exp, log and the left Jacobian (the same (δθ, δt) as cov6)


# ---------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class FilterConfig:
    """The filter's noise model. q_rot (rad²/s³) and q_trans (m²/s³): the white-noise acceleration densities;
    init_sigma_w (rad/s) and init_sigma_v (m/s): the velocity uncertainty a track starts with; cov_scale: the
    factor on each measurement's cov6; cov_floor_rad, cov_floor_m: standard deviations added in quadrature
    to every measurement (the PnP covariance of keypoints with correlated errors is optimistic); gate_p: the
    χ²₆ probability of the innovation gate (0 disables it)."""

    q_rot: float = 2.0
    q_trans: float = 0.02
    init_sigma_w: float = 1.0
    init_sigma_v: float = 0.2
    cov_scale: float = 1.0
    cov_floor_rad: float = 0.0
    cov_floor_m: float = 0.0
    gate_p: float = 0.9999

    def __post_init__(self) -> None:
        for name in ("q_rot", "q_trans", "init_sigma_w", "init_sigma_v", "cov_scale"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"FilterConfig.{name} must be a positive number, got {v!r}")
        for name in ("cov_floor_rad", "cov_floor_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"FilterConfig.{name} must be >= 0, got {v!r}")
        if not 0.0 <= self.gate_p < 1.0:
            raise ValueError(f"FilterConfig.gate_p must lie in [0, 1), got {self.gate_p!r}")

    @property
    def gate(self) -> float:
        """The NIS threshold: the χ²₆ quantile of gate_p (inf when the gate is off)."""
        return float(chdtri(DOF, 1.0 - self.gate_p)) if self.gate_p > 0 else float("inf")


# ---------------------------------------------------------------------------------------------- state


@dataclass
class FilterState:
    """R (3x3), t (3, m): T_cam_model; w (3, rad/s), v (3, m/s): the camera-frame velocities; P: 12x12."""

    R: np.ndarray
    t: np.ndarray
    w: np.ndarray
    v: np.ndarray
    P: np.ndarray

    @property
    def cov6(self) -> np.ndarray:
        """The pose block of P, ordered (δθ, δt) like keyloc's cov6."""
        return self.P[:6, :6].copy()


def measurement_covariance(cov6: np.ndarray, config: FilterConfig) -> np.ndarray:
    """C = cov_scale·cov6 + diag(floor_rad², floor_rad², floor_rad², floor_m², floor_m², floor_m²), symmetrised;
    ValueError when it is not a finite 6x6."""
    c = np.asarray(cov6, np.float64)
    if c.shape != (6, 6) or not np.all(np.isfinite(c)):
        raise ValueError(f"cov6 must be a finite 6x6 matrix, got shape {c.shape}")
    floor = np.r_[np.full(3, config.cov_floor_rad**2), np.full(3, config.cov_floor_m**2)]
    return 0.5 * (c + c.T) * config.cov_scale + np.diag(floor)


def initial_state(R: np.ndarray, t: np.ndarray, cov6: np.ndarray, config: FilterConfig) -> FilterState:
    """A track started at a measured pose: zero velocity, P = diag(C, init_sigma_w² I, init_sigma_v² I)."""
    P = np.zeros((12, 12))
    P[:6, :6] = measurement_covariance(cov6, config)
    P[6:9, 6:9] = np.eye(3) * config.init_sigma_w**2
    P[9:, 9:] = np.eye(3) * config.init_sigma_v**2
    return FilterState(
        np.asarray(R, np.float64).copy(),
        np.asarray(t, np.float64).reshape(3).copy(),
        np.zeros(3),
        np.zeros(3),
        P,
    )


def process_noise(dt: float, config: FilterConfig) -> np.ndarray:
    """Q of the white-noise acceleration model (module doc) in the error-state order (δθ, δt, δω, δv)."""
    Q = np.zeros((12, 12))
    for q, p, d in ((config.q_rot, 0, 6), (config.q_trans, 3, 9)):
        i3 = np.eye(3) * q
        Q[p : p + 3, p : p + 3] = i3 * dt**3 / 3.0
        Q[p : p + 3, d : d + 3] = i3 * dt**2 / 2.0
        Q[d : d + 3, p : p + 3] = i3 * dt**2 / 2.0
        Q[d : d + 3, d : d + 3] = i3 * dt
    return Q


def predict(state: FilterState, dt: float, config: FilterConfig) -> FilterState:
    """The state dt seconds later (module doc); dt ≥ 0."""
    if not (np.isfinite(dt) and dt >= 0):
        raise ValueError(f"dt must be a finite time step >= 0 s, got {dt!r}")
    wdt = state.w * dt
    F = np.eye(12)
    F[:3, :3] = so3_exp(wdt)
    F[:3, 6:9] = left_jacobian(wdt) * dt
    F[3:6, 9:12] = np.eye(3) * dt
    P = F @ state.P @ F.T + process_noise(dt, config)
    return FilterState(
        so3_exp(wdt) @ state.R, state.t + state.v * dt, state.w.copy(), state.v.copy(), 0.5 * (P + P.T)
    )


def innovation(state: FilterState, R_m: np.ndarray, t_m: np.ndarray, C: np.ndarray):
    """(y, S, NIS) of a measured pose with covariance C (module doc)."""
    y = pose_error(R_m, t_m, state.R, state.t)
    S = state.P[:6, :6] + C
    return y, S, float(y @ np.linalg.solve(S, y))


def update(
    state: FilterState, R_m: np.ndarray, t_m: np.ndarray, cov6: np.ndarray, config: FilterConfig
) -> tuple[FilterState, float, bool]:
    """(state after the measurement, its NIS, accepted). A measurement outside the gate leaves the state as it
    was (accepted False)."""
    C = measurement_covariance(cov6, config)
    y, S, nis = innovation(state, R_m, t_m, C)
    if not nis <= config.gate:
        return state, nis, False
    PHt = state.P[:, :6]
    Kg = np.linalg.solve(S, PHt.T).T  # P Hᵀ S⁻¹ (S symmetric)
    dx = Kg @ y
    IKH = np.eye(12)
    IKH[:, :6] -= Kg
    P = IKH @ state.P @ IKH.T + Kg @ C @ Kg.T
    new = FilterState(
        so3_exp(dx[:3]) @ state.R, state.t + dx[3:6], state.w + dx[6:9], state.v + dx[9:12], 0.5 * (P + P.T)
    )
    return new, nis, True


# ---------------------------------------------------------------------------------------------- consistency


def nees(R_true: np.ndarray, t_true: np.ndarray, R: np.ndarray, t: np.ndarray, cov6: np.ndarray) -> float:
    """eᵀ cov6⁻¹ e with e the (δθ, δt) between the estimate (R, t) and the truth (keyloc.convert.refine.nees):
    χ²₆-distributed for a consistent estimate."""
    return pose_nees(R, t, R_true, t_true, cov6)


NEES_BAND = (4.0, 8.0)  # the mean NEES a consistent 6-dof pose filter is accepted with (issue 30's goal)


def nees_check(values: np.ndarray, band: tuple[float, float] = NEES_BAND) -> tuple[float, bool]:
    """(mean NEES over the finite values, whether it lies in band)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("nees_check: no finite NEES values")
    m = float(v.mean())
    return m, bool(band[0] <= m <= band[1])
