"""Tracking an object through a sequence: the previous filtered pose gives the crop, keyloc's estimate gives
keypoints -> PnP pose with cov6, and the filter of keyloc/track/filter.py fuses them.

Per frame (`Tracker.step`), with the two callables of keyloc.convert.estimate (`keypoints(box)`, `solve`):

1. A track exists: predict the filter to the frame's time. While the track is held (fewer than `lost_after`
   frames in a row without an accepted measurement) and fewer than `search_after` frames in a row were missed,
   the crop is the box of the object's hull at the predicted pose (crop.box_from_hull): the localiser does not
   run, nor the refine pass. Otherwise (no track yet, lost, or `search_after` misses: the object left the
   predicted box, e.g. behind an occluder) the localiser searches the whole image (`keypoints(None)`, with the
   model's refine pass); a held track keeps coasting on its prediction meanwhile.
2. The measurement is accepted when PnP found a pose with a finite cov6, the pose confidence is valid
   (`use_confidence`), and, on a held track, its innovation passes the filter's χ² gate. Accepted: the filter
   is updated (a new or lost track starts afresh at the measured pose with zero velocity). A valid detection of
   the localiser's search that fails the gate restarts the track there too (the coasted prediction is what is
   wrong after an occlusion). Otherwise the frame
   is a prediction only, and its covariance grows.
3. The frame's record (`TrackFrame`): the filtered pose with its 6x6 covariance (the prediction on a frame
   without measurement; none before the first detection and while lost), the measurement, the status.

Statuses: "init" (a track started or restarted here), "updated", "predicted" (no accepted measurement, the
track held), "lost" (no track: `lost_after` misses in a row, or none yet).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from keyloc.convert import estimate as E
from keyloc.convert.crop import box_from_hull
from keyloc.track import filter as F

STATUSES = ("init", "updated", "predicted", "lost")


@dataclass(frozen=True)
class TrackConfig:
    """fps: the frame rate of the sequence (dt = 1/fps between frames); lost_after: misses in a row after which
    the track is dropped (no pose is reported until a new detection); search_after: misses in a row after which
    the localiser searches the image again (the track still coasts until lost_after); use_confidence: gate measurements by the pose
    confidence's `valid`; box_scale: the predicted box grows by this factor about its centre (1: the hull's box);
    filter: the FilterConfig."""

    fps: float = 30.0
    lost_after: int = 15
    search_after: int = 3
    use_confidence: bool = True
    box_scale: float = 1.0
    filter: F.FilterConfig = field(default_factory=F.FilterConfig)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"TrackConfig.fps must be a positive frame rate, got {self.fps!r}")
        if not (isinstance(self.lost_after, int) and self.lost_after >= 1):
            raise ValueError(f"TrackConfig.lost_after must be an integer >= 1, got {self.lost_after!r}")
        if not (isinstance(self.search_after, int) and self.search_after >= 1):
            raise ValueError(f"TrackConfig.search_after must be an integer >= 1, got {self.search_after!r}")
        if not (np.isfinite(self.box_scale) and self.box_scale > 0):
            raise ValueError(f"TrackConfig.box_scale must be > 0, got {self.box_scale!r}")


@dataclass
class TrackFrame:
    """One frame of a track. R, t, cov6: the filtered pose (None while lost); measured: the estimate's pose
    object (docs/formats.md) or None; accepted: it updated the filter; nis: its innovation's NIS (None without
    a held track); box, box_source ("prediction" or "localizer"); confidence: the estimate's."""

    index: int
    time_s: float
    status: str
    R: np.ndarray | None
    t: np.ndarray | None
    cov6: np.ndarray | None
    measured: dict | None
    accepted: bool
    nis: float | None
    box: np.ndarray | None
    box_source: str
    confidence: dict | None
    misses: int
    ms: float
    reason: str = ""

    def to_json(self) -> dict:
        m = self.measured or {}
        return {
            "index": self.index,
            "time_s": self.time_s,
            "status": self.status,
            "R": None if self.R is None else self.R.tolist(),
            "t": None if self.t is None else self.t.tolist(),
            "cov6": None if self.cov6 is None else self.cov6.tolist(),
            "frame": "T_cam_model",
            "measured": None
            if not m.get("success")
            else {"R": m["R"], "t": m["t"], "cov6": m.get("cov6"), "inliers": m.get("inliers")},
            "accepted": self.accepted,
            "nis": self.nis,
            "box": None if self.box is None else [float(v) for v in self.box],
            "box_source": self.box_source,
            "confidence_valid": None if self.confidence is None else bool(self.confidence.get("valid")),
            "misses": self.misses,
            "ms": self.ms,
            "reason": self.reason,
        }


def scaled_box(box: np.ndarray, scale: float) -> np.ndarray:
    """(x0, y0, x1, y1) grown by `scale` about its centre."""
    c = 0.5 * (box[:2] + box[2:])
    h = 0.5 * (box[2:] - box[:2]) * scale
    return np.r_[c - h, c + h]


class Tracker:
    """The per-frame loop of the module doc. xyz: the keypoint set (m, model frame); K; image_size (w, h);
    estimate_config: the Predictor's (its refine pass runs on re-detection only); hull_m: the object's hull
    (model frame), for the predicted box."""

    def __init__(
        self,
        xyz: np.ndarray,
        K: np.ndarray,
        image_size: tuple[int, int],
        estimate_config: E.EstimateConfig,
        hull_m: np.ndarray,
        config: TrackConfig | None = None,
    ) -> None:
        self.xyz = np.asarray(xyz, np.float64)
        self.K = np.asarray(K, np.float64)
        self.image_size = image_size
        self.detect_config = estimate_config
        self.track_config_est = replace(estimate_config, refine=False)
        self.hull = np.asarray(hull_m, np.float64)
        self.config = config or TrackConfig()
        self.state: F.FilterState | None = None
        self.misses = 0
        self.index = 0

    @property
    def held(self) -> bool:
        return self.state is not None and self.misses < self.config.lost_after

    def predicted(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The pose (R, t) the next step predicts while the track is held (for a prior-knowledge model's prior
        channels), else None. Does not change the state."""
        if not self.held:
            return None
        st = F.predict(self.state, 1.0 / self.config.fps, self.config.filter)
        return st.R, st.t

    def step(self, keypoints: Callable[[np.ndarray | None], dict], solve: Callable[..., dict]) -> TrackFrame:
        """Track one frame (module doc); frames are 1/fps apart."""
        t0 = time.perf_counter()
        cfg = self.config
        index, time_s = self.index, self.index / cfg.fps
        self.index += 1
        if self.state is not None:
            self.state = F.predict(self.state, 1.0 / cfg.fps, cfg.filter)
        box = None
        if self.held and self.misses < cfg.search_after:
            box = box_from_hull(self.hull, self.K, self.state.R, self.state.t)
            if box is not None:
                box = scaled_box(np.asarray(box, np.float64), cfg.box_scale)
        if box is not None:
            est = E.estimate(
                lambda b: keypoints(box if b is None else b), solve, self.xyz, self.K, self.image_size,
                self.track_config_est,
            )  # fmt: skip
            source = "prediction"
        else:
            est = E.estimate(keypoints, solve, self.xyz, self.K, self.image_size, self.detect_config)
            source = "localizer"
        pose, conf = est["pose"], est.get("confidence")
        ok, reason = self._measurement_ok(pose, conf)
        accepted, nis, status = False, None, "predicted"
        if ok:
            Rm, tm = np.asarray(pose["R"], np.float64), np.asarray(pose["t"], np.float64)
            cov6 = np.asarray(pose["cov6"], np.float64)
            if self.held:
                self.state, nis, accepted = F.update(self.state, Rm, tm, cov6, cfg.filter)
                status = "updated" if accepted else "predicted"
                reason = "" if accepted else f"outside the χ² gate (NIS {nis:.1f} > {cfg.filter.gate:.1f})"
            if self.held and not accepted and source == "localizer":
                # a valid detection of the search beats a coasted prediction it disagrees with: restart there
                self.state, accepted, status = F.initial_state(Rm, tm, cov6, cfg.filter), True, "init"
            elif not self.held:
                self.state, accepted, status = F.initial_state(Rm, tm, cov6, cfg.filter), True, "init"
        if accepted:
            self.misses = 0
        else:
            self.misses += 1
            if not self.held:
                status = "lost"
        shown = self.state if self.held or status == "init" else None
        return TrackFrame(
            index=index,
            time_s=time_s,
            status=status,
            R=None if shown is None else shown.R.copy(),
            t=None if shown is None else shown.t.copy(),
            cov6=None if shown is None else shown.cov6,
            measured=pose if pose.get("success") else None,
            accepted=accepted,
            nis=nis,
            box=est.get("box") if est.get("box") is not None else box,
            box_source=source,
            confidence=conf,
            misses=self.misses,
            ms=1e3 * (time.perf_counter() - t0),
            reason=reason,
        )

    def _measurement_ok(self, pose: dict, conf: dict | None) -> tuple[bool, str]:
        if not pose.get("success"):
            return False, "; ".join(pose.get("notes") or ["no pose"])
        c = pose.get("cov6")
        if c is None or not np.all(np.isfinite(np.asarray(c, np.float64))):
            return False, "the pose has no finite cov6"
        if self.config.use_confidence and conf is not None and not conf.get("valid", True):
            return False, "pose confidence not valid: " + "; ".join(conf.get("reasons") or [])
        return True, ""
