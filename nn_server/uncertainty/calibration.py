"""Covariance calibration: one scale per method so that Mahalanobis coverage matches the 2-D Gaussian ideal.

For an error e with covariance Sigma, d**2 = e^T Sigma^-1 e is chi2(2) when Sigma is right, so the fraction of
keypoints with d <= s (precision@s) is ideally 1 - exp(-s**2/2): 0.393 at s = 1. Scaling Sigma by k scales d**2 by
1/k, so the coverage at s after scaling is  P(d**2 <= k s**2).

Fit (exact and robust): k = Q_q(d**2) with q = 1 - exp(-1/2), the empirical q-quantile (numpy "inverted_cdf": the
smallest observed d**2 whose empirical CDF reaches q). Then the calibrated coverage at s = 1 on the fitting split is
ceil(q N)/N, within 1/N of the ideal, and the fit depends only on ranks, so gross outliers (a keypoint decoded on
the wrong blob) cannot drag it. Only s = 1 is matched; the rest of the curve is reported beside the ideal and the
uncalibrated curve so that a user sees the shape mismatch.

tau_obs**-1 for the ``explicit`` method (observation_variance) is fitted on the same held-out split first.

Checkpoint field ``calibration`` (plain types): Calibration.to_dict() ->
    {"scales": {method: k}, "obs_var_px2": float | None, "target_s": 1.0, "n_keypoints": int, "t": int,
     "coverage_s": [...], "ideal": [...], "coverage_uncal": {method: [...]}, "coverage_cal": {method: [...]}}
Calibration.from_dict also accepts a flat {method: k} dict.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from keyloc.decode import binned_scale  # noqa: F401  (the scale rule, kept importable here)
from nn_server.uncertainty.covariance import METHODS

TARGET_S = 1.0
REPORT_S = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


def ideal_coverage(s: float | np.ndarray) -> np.ndarray:
    """1 - exp(-s**2 / 2): the fraction of a 2-D Gaussian within Mahalanobis radius s."""
    s = np.asarray(s, dtype=np.float64)
    return 1.0 - np.exp(-0.5 * s * s)


def mahalanobis_sq(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """d**2 = e^T Sigma^-1 e for errors [N, 2] and covariances [N, 2, 2] (symmetric positive definite)."""
    e = np.asarray(err, dtype=np.float64)
    s = np.asarray(cov, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != 2 or s.shape != (e.shape[0], 2, 2):
        raise ValueError(f"err must be [N, 2] and cov [N, 2, 2]; got {e.shape}, {s.shape}")
    a, b, c = s[:, 0, 0], 0.5 * (s[:, 0, 1] + s[:, 1, 0]), s[:, 1, 1]
    det = a * c - b * b
    if not (np.all(det > 0) and np.all(a > 0)):
        raise ValueError("covariances must be positive definite")
    eu, ev = e[:, 0], e[:, 1]
    return (c * eu * eu - 2 * b * eu * ev + a * ev * ev) / det


def coverage(d2: np.ndarray, s: float | Sequence[float], scale: float = 1.0) -> np.ndarray:
    """Fraction of d**2 / scale <= s**2 (coverage after multiplying every covariance by ``scale``)."""
    d2 = np.asarray(d2, dtype=np.float64)
    s = np.atleast_1d(np.asarray(s, dtype=np.float64))
    return (d2[None, :] <= scale * s[:, None] ** 2).mean(axis=1)


def fit_scale(d2: np.ndarray, s: float = TARGET_S) -> float:
    """k with coverage(d2, s, k) = ideal_coverage(s) (to within 1/N): the empirical ideal_coverage(s)-quantile of
    d**2, divided by s**2."""
    d2 = np.asarray(d2, dtype=np.float64)
    if d2.size == 0 or not np.isfinite(d2).all():
        raise ValueError("need at least one finite d**2 to calibrate")
    k = float(np.quantile(d2, float(ideal_coverage(s)), method="inverted_cdf")) / (s * s)
    if k <= 0:
        raise ValueError("calibration quantile is 0: errors are exactly zero for most keypoints")
    return k


def observation_variance(err_px: np.ndarray) -> float:
    """tau_obs**-1 (px**2): the per-axis mean squared decoding error, mean over keypoints and both axes of e**2.

    Per axis because ``explicit`` adds it as tau_obs**-1 * I; the trace of that term then equals the mean |e|**2.
    """
    e = np.asarray(err_px, dtype=np.float64).reshape(-1, 2)
    if e.shape[0] == 0:
        raise ValueError("no errors to estimate the observation variance from")
    return float(np.mean(e * e))


@dataclass
class Calibration:
    """Per-method covariance scales (and tau_obs**-1) fitted on a held-out split; see the module docstring."""

    scales: dict[str, float] = field(default_factory=dict)
    obs_var_px2: float | None = None
    target_s: float = TARGET_S
    n_keypoints: int = 0
    t: int = 0
    coverage_s: list[float] = field(default_factory=lambda: list(REPORT_S))
    coverage_uncal: dict[str, list[float]] = field(default_factory=dict)
    coverage_cal: dict[str, list[float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for m, k in self.scales.items():
            if m not in METHODS:
                raise ValueError(f"unknown covariance method {m!r} in calibration")
            if not (isinstance(k, int | float) and math.isfinite(k) and k > 0):
                raise ValueError(f"calibration scale for {m!r} must be finite and > 0, got {k!r}")
        if self.obs_var_px2 is not None and not (math.isfinite(self.obs_var_px2) and self.obs_var_px2 >= 0):
            raise ValueError(f"obs_var_px2 must be finite and >= 0, got {self.obs_var_px2}")

    def to_dict(self) -> dict:
        return {
            "scales": {m: float(k) for m, k in self.scales.items()},
            "obs_var_px2": None if self.obs_var_px2 is None else float(self.obs_var_px2),
            "target_s": float(self.target_s),
            "n_keypoints": int(self.n_keypoints),
            "t": int(self.t),
            "coverage_s": [float(s) for s in self.coverage_s],
            "ideal": [float(v) for v in ideal_coverage(np.asarray(self.coverage_s))],
            "coverage_uncal": {m: [float(v) for v in c] for m, c in self.coverage_uncal.items()},
            "coverage_cal": {m: [float(v) for v in c] for m, c in self.coverage_cal.items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        if not isinstance(d, dict):
            raise ValueError("calibration must be a dict")
        if "scales" not in d:  # the flat {method: scale} form
            return cls(scales={m: float(k) for m, k in d.items()})
        return cls(
            scales={m: float(k) for m, k in d["scales"].items()},
            obs_var_px2=d.get("obs_var_px2"),
            target_s=float(d.get("target_s", TARGET_S)),
            n_keypoints=int(d.get("n_keypoints", 0)),
            t=int(d.get("t", 0)),
            coverage_s=list(d.get("coverage_s", REPORT_S)),
            coverage_uncal=dict(d.get("coverage_uncal", {})),
            coverage_cal=dict(d.get("coverage_cal", {})),
        )


def fit_from_errors(
    err_px: np.ndarray, covs: dict[str, np.ndarray], obs_var_px2: float | None = None, t: int = 0
) -> Calibration:
    """Calibration from errors [N, 2] (px) and uncalibrated covariances {method: [N, 2, 2]} of the same keypoints."""
    scales, unc, cal = {}, {}, {}
    for m, cv in covs.items():
        d2 = mahalanobis_sq(err_px, cv)
        k = fit_scale(d2)
        scales[m] = k
        unc[m] = coverage(d2, REPORT_S).tolist()
        cal[m] = coverage(d2, REPORT_S, k).tolist()
    return Calibration(
        scales, obs_var_px2, TARGET_S, int(np.asarray(err_px).shape[0]), t, list(REPORT_S), unc, cal
    )


def fit_calibration(
    model,
    frames: Iterable[tuple],
    heatmap_cfg,
    t: int = 20,
    methods: Sequence[str] | None = None,
    seed: int = 0,
    chunk: int = 1,
    bf16: bool = False,
) -> Calibration:
    """Run MC prediction over a held-out split and fit every method's scale (and tau_obs**-1).

    frames: (x [1, C, H, W] network input, uv_gt [K, 2] px in the same frame, visible [K] bool) per image; only
    visible keypoints count. methods: default all four, "heteroscedastic" only when the model has a logvar head.
    Each frame uses generator seed ``seed + frame index``.
    """
    from nn_server.uncertainty.passes import heatmap_spec, raw_covariances, run_passes

    spec = heatmap_spec(heatmap_cfg)
    arrays, gts, vis = [], [], []
    for i, (x, uv_gt, visible) in enumerate(frames):
        arrays.append(run_passes(model, x, spec, t, seed + i, chunk, bf16))
        gts.append(np.asarray(uv_gt, dtype=np.float64))
        vis.append(np.asarray(visible, dtype=bool))
    if not arrays:
        raise ValueError("no frames to calibrate on")
    err = np.concatenate([a.uv[v] - g[v] for a, g, v in zip(arrays, gts, vis)])
    obs_var = observation_variance(err)
    if methods is None:
        methods = [m for m in METHODS if m != "heteroscedastic" or arrays[0].sigma2 is not None]
    covs = {
        m: np.concatenate([raw_covariances(a, m, obs_var)[v] for a, v in zip(arrays, vis)]) for m in methods
    }
    return fit_from_errors(err, covs, obs_var, t)


def calibrate_trainer(trainer, samples: Sequence, *args, **kwargs) -> Calibration:
    """Fit the calibration of a part-1 ``nn_server.trainer.Trainer`` on held-out ``Sample``s and store it: the
    other arguments are fit_calibration's (t=20, methods=None, seed=0, chunk=1, bf16=False).

    Each sample goes through trainer.prepare(train=False) (the inference crop/resize, never ground truth) and
    trainer.input_tensor; errors and covariances are compared in the network input frame, which gives the same
    d**2 as the image frame (both map by the same linear transform). Only keypoints with vis = 3 inside the input
    count. Sets trainer.calibration = Calibration.to_dict(), which the checkpoint saves and predict applies.
    """
    with trainer.lock:
        frames = []
        for s in samples:
            prep = trainer.prepare(s, train=False)
            frames.append((trainer.input_tensor([prep]), prep.uv, prep.visible))
        cal = fit_calibration(trainer.model, frames, trainer.heatmap, *args, **kwargs)
        trainer.calibration = cal.to_dict()
    return cal


def fit_binned_scales(d2: np.ndarray, score: np.ndarray, n_bins: int = 4, min_count: int = 20) -> dict:
    """One covariance scale per bin of the keypoints' scores (bin edges at the score's quantiles), each fitted as
    fit_scale does, so that coverage at s = 1 is ideal within every bin: {"edges": [n_bins - 1 inner edges],
    "scales": [n_bins]}. A network's score (its peak probability mass) tells a sharp, visible keypoint from a
    diffuse, occluded one, so one global scale is too wide for the first and too narrow for the second; a bin
    with fewer than min_count keypoints takes the global scale. keyloc.decode.binned_scale applies the result."""
    d2 = np.asarray(d2, np.float64)
    score = np.asarray(score, np.float64)
    k_all = fit_scale(d2)
    edges = np.quantile(score, np.arange(1, n_bins) / n_bins) if len(score) else np.zeros(n_bins - 1)
    bins = np.digitize(score, edges)
    scales = [fit_scale(d2[bins == b]) if (bins == b).sum() >= min_count else k_all for b in range(n_bins)]
    return {"edges": [float(e) for e in edges], "scales": [float(s) for s in scales], "global": k_all}
