"""Keypoint covariances from MC-dropout passes (PK-ROKED section IV), as plain numpy functions.

Units. Heatmap arrays are indexed in heatmap *cells*; cell (i, j) has its centre at cell coordinate (j, i)
(u = column, v = row). A cell coordinate u_c maps to the input pixel u = s*u_c + (s - 1)/2 for stride s
(nn_server.heatmaps owns that rule). Covariances therefore scale by s**2 from cells**2 to input px**2, and every
function here returns input-image px**2 (the state units an EKF consumes), unless its name says cells.

Methods:
- ``moments``: intensity-weighted second moments of the belief map (mean of the t heatmaps) over the connected
  region holding the decoded location where B >= tau*max(B), tau = 0.05, divided by the Gaussian truncation
  factor c(tau), plus the stride quantisation floor (s**2/12)*I.
- ``moments_paper``: the paper's literal variant, the belief map binarised at tau = 0.6; corrected by c = r**2/4.
- ``explicit``: PK-ROKED Eq. 2, sample covariance of the t decoded locations + tau_obs**-1 * I.
- ``heteroscedastic``: sample covariance + the mean predicted aleatoric variance sigma**2 * I (Kendall & Gal 2017).
- ``to_image_frame``: the one function that maps a location and covariance from a crop/resize to the image.
- ``softmax_mixture`` (keyloc.decode): the mixture of the t spatial softmaxes of a softmax-trained network.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

# the stride floor and the softmax mixture are the core package's (keyloc/decode.py), kept importable here
from keyloc.decode import quantisation_floor, softmax_mixture  # noqa: F401

METHODS = ("moments", "moments_paper", "explicit", "heteroscedastic")
DEFAULT_TAU = 0.05
PAPER_TAU = 0.6


def truncation_factor(tau: float) -> float:
    """Fraction of a 2-D Gaussian's covariance kept when it is cut at density level tau * peak.

    The region B >= tau*max is the ellipse r**2 <= R with R = -2 ln tau (r the Mahalanobis radius). With r**2
    distributed chi2(2) (density e^{-q/2}/2), E[x x^T | r**2 <= R] = c * Sigma with
        c(tau) = 1 - (R/2) * tau / (1 - tau).
    For tau = 0.05: R = 5.991, c = 0.8423.
    """
    if not 0.0 < tau < 1.0:
        raise ValueError(f"tau must lie in (0, 1), got {tau}")
    r2 = -2.0 * math.log(tau)
    return 1.0 - 0.5 * r2 * tau / (1.0 - tau)


def binarised_factor(tau: float) -> float:
    """Covariance fraction of the *uniform* ellipse r**2 <= R, R = -2 ln tau: c = R/4 (0.2554 at tau = 0.6).

    A uniform disk of radius r has per-axis second moment r**2/4; the Gaussian's level set at tau is that disk in
    whitened coordinates.
    """
    if not 0.0 < tau < 1.0:
        raise ValueError(f"tau must lie in (0, 1), got {tau}")
    return -2.0 * math.log(tau) / 4.0


def _region(belief: np.ndarray, uv_cell: np.ndarray, tau: float) -> np.ndarray:
    """Boolean mask of the 8-connected component of {B >= tau*max(B)} that holds the decoded location.

    If the cell under uv is below threshold (a decoded location can fall just outside a narrow blob), the
    component of the above-threshold cell nearest to uv is used.
    """
    peak = float(belief.max())
    above = belief >= tau * peak
    labels, n = ndimage.label(above, structure=np.ones((3, 3), dtype=bool))
    h, w = belief.shape
    j = int(np.clip(round(float(uv_cell[0])), 0, w - 1))
    i = int(np.clip(round(float(uv_cell[1])), 0, h - 1))
    lab = labels[i, j]
    if lab == 0:
        ii, jj = np.nonzero(above)
        k = int(np.argmin((jj - uv_cell[0]) ** 2 + (ii - uv_cell[1]) ** 2))
        lab = labels[ii[k], jj[k]]
    return labels == lab


def _central_moments(weights: np.ndarray, mask: np.ndarray, uv_cell: np.ndarray) -> np.ndarray:
    """Weighted second moments (cells**2) of the masked cells about uv_cell, normalised by the total weight mu00."""
    ii, jj = np.nonzero(mask)
    wgt = weights[ii, jj].astype(np.float64)
    du = jj - float(uv_cell[0])
    dv = ii - float(uv_cell[1])
    m00 = wgt.sum()
    cuu = (wgt * du * du).sum() / m00
    cvv = (wgt * dv * dv).sum() / m00
    cuv = (wgt * du * dv).sum() / m00
    return np.array([[cuu, cuv], [cuv, cvv]])


def _check_belief(belief: np.ndarray) -> np.ndarray:
    b = np.asarray(belief, dtype=np.float64)
    if b.ndim != 2:
        raise ValueError(f"belief map must be 2-D [h, w], got shape {b.shape}")
    b = np.clip(b, 0.0, None)
    if not np.isfinite(b).all():
        raise ValueError("belief map holds non-finite values")
    return b


def moments_cells(belief: np.ndarray, uv_cell: np.ndarray, tau: float = DEFAULT_TAU) -> np.ndarray | None:
    """Truncation-corrected intensity moments of a belief map about uv_cell, in cells**2 (no floor).

    Sigma_cells = (sum_R B (x - uv)(x - uv)^T / sum_R B) / c(tau), R the connected region of B >= tau*max(B) that
    holds uv. Returns None when the map is all zero (no evidence for a location).
    """
    b = _check_belief(belief)
    if b.max() <= 0.0:
        return None
    uv = np.asarray(uv_cell, dtype=np.float64)
    mask = _region(b, uv, tau)
    return _central_moments(b, mask, uv) / truncation_factor(tau)


def moments(
    belief: np.ndarray, uv_cell: np.ndarray, stride: int, tau: float = DEFAULT_TAU
) -> np.ndarray | None:
    """The ``moments`` covariance in input px**2: s**2 * moments_cells(B, uv, tau) + (s**2/12) * I.

    belief: [h, w] mean of the t heatmaps of one keypoint (clipped at 0 here); uv_cell: decoded location in cell
    coordinates. None when the map is all zero.
    """
    sig = moments_cells(belief, uv_cell, tau)
    if sig is None:
        return None
    return float(stride) ** 2 * sig + quantisation_floor(stride)


def moments_paper(
    belief: np.ndarray, uv_cell: np.ndarray, stride: int, tau: float = PAPER_TAU
) -> np.ndarray | None:
    """The paper's literal variant, corrected: binarise B at tau = 0.6, normalise, take second moments about uv.

    The uniform weight over the level set {B >= 0.6 max} yields c = r**2/4 = 0.2554 of a Gaussian's Sigma, so keyloc
    divides by c (the paper reports the uncorrected value). Then s**2 * (.) + (s**2/12) I as for ``moments``.
    Accuracy is poor: the level set at 0.6 holds few cells, so cell counting dominates (see
    docs/guide/uncertainty.md for the measured errors).
    """
    b = _check_belief(belief)
    if b.max() <= 0.0:
        return None
    uv = np.asarray(uv_cell, dtype=np.float64)
    mask = _region(b, uv, tau)
    sig = _central_moments(np.ones_like(b), mask, uv) / binarised_factor(tau)
    return float(stride) ** 2 * sig + quantisation_floor(stride)


def sample_covariance(samples_uv: np.ndarray) -> np.ndarray:
    """(1/t) sum_i (y_i - ybar)(y_i - ybar)^T of t decoded locations [t, 2] (PK-ROKED Eq. 2 uses 1/t, not 1/(t-1))."""
    y = np.asarray(samples_uv, dtype=np.float64)
    if y.ndim != 2 or y.shape[1] != 2 or y.shape[0] < 1:
        raise ValueError(f"samples must be [t, 2] with t >= 1, got shape {y.shape}")
    # Shift by the first sample before centring: identical samples then give exactly 0 (y - mean(y) alone can
    # leave rounding residue of order eps * |y|), and the shift removes cancellation at large pixel coordinates.
    z = y - y[0]
    d = z - z.mean(axis=0)
    return d.T @ d / y.shape[0]


def explicit(samples_uv_px: np.ndarray, obs_var_px2: float) -> np.ndarray:
    """PK-ROKED Eq. 2: sample covariance of the t decoded locations (px) + tau_obs**-1 * I.

    obs_var_px2 = tau_obs**-1, the per-axis mean squared decoding error on the validation split (px**2), see
    nn_server.uncertainty.calibration.observation_variance.
    """
    if not (obs_var_px2 >= 0.0 and math.isfinite(obs_var_px2)):
        raise ValueError(f"obs_var_px2 must be finite and >= 0, got {obs_var_px2}")
    return sample_covariance(samples_uv_px) + obs_var_px2 * np.eye(2)


def heteroscedastic(samples_uv_px: np.ndarray, sigma2_px2: np.ndarray | float) -> np.ndarray:
    """Sample covariance of the t decoded locations + mean_i(sigma_i**2) * I (Kendall & Gal 2017, Eq. 9).

    sigma2_px2: the per-axis aleatoric variance read from the log-variance head at each pass's decoded location
    ([t] or a scalar), px**2. It takes the place of the global tau_obs**-1 of ``explicit``.
    """
    s2 = np.asarray(sigma2_px2, dtype=np.float64)
    if not (np.isfinite(s2).all() and (s2 >= 0).all()):
        raise ValueError("sigma2_px2 must be finite and >= 0")
    return sample_covariance(samples_uv_px) + float(s2.mean()) * np.eye(2)


def _scale_vec(scale: float | np.ndarray) -> np.ndarray:
    s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (2,)).copy()
    if not (np.isfinite(s).all() and (s > 0).all()):
        raise ValueError(f"scale must be finite and > 0, got {scale}")
    return s


def to_image_frame(
    uv_crop: np.ndarray, cov_crop: np.ndarray, scale: float | np.ndarray, offset: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Map locations [.., 2] and covariances [.., 2, 2] from a crop/resize frame to the image frame.

    The network saw a box of the image whose top-left pixel is image pixel ``offset`` = (x0, y0) (its top-left
    corner at (x0 - 0.5, y0 - 0.5); fractional offsets allowed), resized by ``scale`` = crop px per image px
    (a scalar, or (sx, sy)). Under the pixel-centre rule, crop coordinate x_c sits at image coordinate
        x = (x_c + 0.5) / s - 0.5 + x0,
    so with D = diag(1/sx, 1/sy):  Sigma_img = D Sigma_crop D   (= Sigma_crop / s**2 for isotropic s).
    A full-image resize is offset = (0, 0); a plain crop is scale = 1.
    """
    s = _scale_vec(scale)
    off = np.asarray(offset, dtype=np.float64)
    uv = (np.asarray(uv_crop, dtype=np.float64) + 0.5) / s - 0.5 + off
    d = 1.0 / s
    cov = np.asarray(cov_crop, dtype=np.float64) * np.outer(d, d)
    return uv, cov


def to_crop_frame(
    uv_img: np.ndarray, cov_img: np.ndarray, scale: float | np.ndarray, offset: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of to_image_frame (for priors sent in image pixels): x_c = (x - x0 + 0.5) * s - 0.5."""
    s = _scale_vec(scale)
    off = np.asarray(offset, dtype=np.float64)
    uv = (np.asarray(uv_img, dtype=np.float64) - off + 0.5) * s - 0.5
    cov = np.asarray(cov_img, dtype=np.float64) * np.outer(s, s)
    return uv, cov
