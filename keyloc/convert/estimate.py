"""Keypoints -> pose, written once: selection, PnP, the optional refine pass, the pose confidence.

Every image -> pose path of keyloc runs `estimate`: the service Predictor (clients/predictor.py, keypoints from
the NN service, PnP on the scene service), the ONNX runtime (clients/onnx_predict.py), the validation and
evaluation loops of `keyloc train --pool` (clients/train_pool.py), the benchmarks and the LM-O experiment. They
differ only in the two callables they pass:

- `keypoints(box)` -> a keypoint prediction: {"found": bool, "uv" [K, 2] image px, "cov" [K, 2, 2] px²,
  "score" [K], "box", "localizer_score", ...}; box None lets the localiser find the object, a box crops there.
  `found` False (the localiser's best score is below its threshold) carries no keypoints.
- `solve(uv, cov, used, spec)` -> the `pose` object of docs/formats.md (R, t, inliers into the full list, cov6,
  success, notes); `solve_in_process` runs keyloc.convert.pnp here.

The flow (docs/guide/convert.md):
1. keypoints(None); not found: no pose, `confidence.valid` false ("object not found").
2. used = select_keypoints(uv, score, min_score, image size): finite, scored, on the image.
3. pose = solve(...) on the used keypoints, their covariances floored at 1/12 px² (floor_covariances).
4. With `refine` and a hull: crop again at the box of the first pose's projected hull (crop.box_from_hull) and
   redo 2-3 when the second pass finds the object. The confidence keeps the FIRST pass's localiser score: the
   refine pass crops at the caller's box and has no localiser score of its own.
5. confidence = confidence.decide(pose_statistics(...), params).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from keyloc.convert import confidence as conf
from keyloc.convert.crop import box_from_hull
from keyloc.convert.pnp import (
    DEFAULT_METHOD,
    DEFAULT_RANSAC_PX,
    METHODS,
    PnPError,
    select_keypoints,
    solve_pnp,
)

COV_FLOOR_PX2 = 1.0 / 12.0  # the variance of a uniform one-pixel quantisation error
# A "no keypoint" covariance: finite and huge, so it lies outside every Mahalanobis radius (precision@s).
ABSENT_COV_PX2 = 1e12


@dataclass(frozen=True)
class PnPSpec:
    """A PnP configuration written like the result's `method`: "[ransac+]METHOD[+lm|+weighted]", e.g.
    "epnp_iterative", "ransac+sqpnp", "iterative+weighted"."""

    method: str = DEFAULT_METHOD
    ransac: bool = False
    refine: str | None = None
    ransac_px: float = DEFAULT_RANSAC_PX

    @classmethod
    def parse(cls, text: str, ransac_px: float = DEFAULT_RANSAC_PX) -> PnPSpec:
        parts = [p for p in text.strip().lower().split("+") if p]
        ransac = bool(parts) and parts[0] == "ransac"
        if ransac:
            parts = parts[1:]
        refine = None
        if parts and parts[-1] in ("lm", "weighted"):
            refine = parts.pop()
        if len(parts) != 1 or parts[0] not in METHODS:
            raise ValueError(
                f"PnP spec {text!r}: expected [ransac+]METHOD[+lm|+weighted] with METHOD one of {list(METHODS)}"
            )
        return cls(parts[0], ransac, refine, ransac_px)

    def __str__(self) -> str:
        return ("ransac+" if self.ransac else "") + self.method + (f"+{self.refine}" if self.refine else "")

    def args(self) -> dict:
        a: dict = {"method": self.method, "ransac": self.ransac, "ransac_px": self.ransac_px}
        if self.refine:
            a["refine"] = self.refine
        return a


# The two-stage estimator's pose (docs/guide/convert.md): RANSAC over EPnP at 5 px (occluded keypoints are the
# outliers), EPnP + ITERATIVE on the inliers, then Levenberg-Marquardt on them.
TWO_STAGE_PNP = "ransac+epnp_iterative+lm"
TWO_STAGE_RANSAC_PX = 5.0
TWO_STAGE_MIN_SCORE = 0.0


def two_stage_spec() -> PnPSpec:
    return PnPSpec.parse(TWO_STAGE_PNP, TWO_STAGE_RANSAC_PX)


# ---------------------------------------------------------------------------------------------- PnP


def floor_covariances(cov: np.ndarray, floor: float = COV_FLOOR_PX2) -> tuple[np.ndarray, int]:
    """Symmetrised 2x2 covariances with eigenvalues of at least `floor` (px²) where they were below it (a
    degenerate covariance would make the weighted refinement and cov6 meaningless). Returns (cov, how many
    were changed); positive definite ones above the floor are returned unchanged."""
    cov = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
    w, V = np.linalg.eigh(cov)
    low = np.any(w < floor, axis=1)
    if low.any():
        w = np.maximum(w, floor)
        cov = cov.copy()
        cov[low] = (V[low] * w[low, None, :]) @ np.transpose(V[low], (0, 2, 1))
    return np.ascontiguousarray(cov), int(low.sum())


def floored_note(floored: int) -> str:
    return (
        f"{floored} keypoint covariance(s) were not positive definite; eigenvalues floored at "
        f"{COV_FLOOR_PX2:.4g} px²"
    )


def failed_pose(method: str, notes: list[str]) -> dict:
    """The `pose` object of a result without a pose."""
    return {
        "R": None,
        "t": None,
        "frame": "T_cam_model",
        "method": method,
        "inliers": [],
        "reproj_err_px": None,
        "cov6": None,
        "success": False,
        "requested": method,
        "notes": notes,
    }


def solve_in_process(xyz: np.ndarray, K: np.ndarray) -> Callable[..., dict]:
    """The `solve` of `estimate` that runs solve_pnp in this process, as the scene service's solve_pnp op does
    for the service Predictor: floored covariances, inliers mapped to full-list indices, too few keypoints a
    failed pose (any other PnPError a ValueError naming solve_pnp)."""
    K = np.asarray(K, np.float64)

    def solve(uv: np.ndarray, cov: np.ndarray, used: np.ndarray, spec: PnPSpec) -> dict:
        cov_used, floored = None, 0
        if np.all(np.isfinite(cov[used])):
            cov_used, floored = floor_covariances(cov[used])
        try:
            res = solve_pnp(
                xyz[used], uv[used], K, method=spec.method, ransac=spec.ransac, ransac_px=spec.ransac_px,
                refine=spec.refine, cov=cov_used,
            )  # fmt: skip
        except PnPError as e:
            if e.code != "not_enough_keypoints":
                raise ValueError(f"solve_pnp: {e.message}") from None
            return failed_pose(str(spec), [e.message])
        pose = res.to_json()
        pose["inliers"] = [int(used[i]) for i in pose["inliers"]]
        if floored:
            pose.setdefault("notes", []).append(floored_note(floored))
        return pose

    return solve


# ---------------------------------------------------------------------------------------------- confidence


def confidence_params(given: dict | bool | None, stored: dict | None) -> dict | None:
    """The pose-confidence parameters a predictor decides with: the caller's (False: none, so the unfitted χ²
    test), else the model's stored ones, else None; checked by confidence.check_params (a ValueError names the
    field)."""
    params = given if given is not None else stored
    return None if params is None or params is False else conf.check_params(params)


def pose_statistics(
    xyz: np.ndarray,
    uv: np.ndarray,
    cov: np.ndarray,
    used: np.ndarray,
    pose: dict,
    K: np.ndarray,
    localizer_score: float | None,
) -> dict | None:
    """confidence.pose_statistics of a result's pose (None when PnP found none), its covariances floored as for
    PnP (floor_covariances); `used` indexes the keypoints given to PnP (or is a bool mask), pose["inliers"]
    indexes the full list."""
    if not pose.get("success"):
        return None
    used = np.flatnonzero(used) if np.asarray(used).dtype == bool else np.asarray(used, np.int64)
    c = np.asarray(cov, np.float64)
    if len(used) and np.all(np.isfinite(c[used])):
        c = c.copy()
        c[used] = floor_covariances(c[used])[0]
    return conf.pose_statistics(
        xyz,
        uv,
        c,
        K,
        np.asarray(pose["R"], np.float64),
        np.asarray(pose["t"], np.float64),
        np.asarray(pose.get("inliers") or [], np.int64),
        len(used),
        localizer_score,
    )


def confidence_not_found(params: dict | None, localizer_score: float | None) -> dict:
    """The `confidence` when the localiser found no object: valid false, "object not found"."""
    out = conf.decide(None, params, found=False)
    out["localizer_score"] = localizer_score
    return out


# ---------------------------------------------------------------------------------------------- the flow


@dataclass(frozen=True)
class EstimateConfig:
    """How keypoints become a pose: the PnP spec, the minimum keypoint score, whether to run the refine pass
    (which needs the object's hull, model frame, m) and the pose-confidence parameters (None: unfitted)."""

    pnp: PnPSpec
    min_score: float = TWO_STAGE_MIN_SCORE
    refine: bool = False
    hull_m: np.ndarray | None = None
    confidence: dict | None = None


def _keypoints_and_pose(kp: dict, solve, image_size, config: EstimateConfig):
    uv = np.asarray(kp["uv"], np.float64).reshape(-1, 2)
    cov = np.asarray(kp["cov"], np.float64).reshape(-1, 2, 2)
    score = np.asarray(kp["score"], np.float64).reshape(-1)
    used = select_keypoints(uv, score, config.min_score, image_size)
    return uv, cov, score, used, solve(uv, cov, used, config.pnp)


def estimate(
    keypoints: Callable[[np.ndarray | None], dict],
    solve: Callable[..., dict],
    xyz: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    config: EstimateConfig,
) -> dict:
    """One image's keypoints and pose (module doc): {"uv" [K, 2] (NaN when the localiser found nothing), "cov",
    "score", "used" (bool mask), "pose", "found", "box", "localizer_score" (of the pass used; the confidence
    holds the first pass's), "confidence",
    "refined" (the refine pass replaced the first one), "keypoints_xyz", "nn" (the keypoint prediction used)}."""
    n = len(xyz)
    kp = keypoints(None)
    if not kp.get("found", True):
        return {
            "uv": np.full((n, 2), np.nan),
            "cov": np.broadcast_to(np.eye(2) * ABSENT_COV_PX2, (n, 2, 2)).copy(),
            "score": np.zeros(n),
            "used": np.zeros(n, bool),
            "pose": failed_pose(str(config.pnp), [kp.get("reason") or "not found"]),
            "found": False,
            "box": None,
            "localizer_score": kp.get("localizer_score"),
            "confidence": confidence_not_found(config.confidence, kp.get("localizer_score")),
            "refined": False,
            "keypoints_xyz": xyz,
            "nn": kp,
        }
    localizer_score = kp.get("localizer_score")
    uv, cov, score, used, pose = _keypoints_and_pose(kp, solve, image_size, config)
    refined = False
    if config.refine and config.hull_m is not None and pose.get("success"):
        box = box_from_hull(config.hull_m, K, np.asarray(pose["R"]), np.asarray(pose["t"]))
        if box is not None:
            kp2 = keypoints(box)
            if kp2.get("found", True):
                kp, refined = kp2, True
                uv, cov, score, used, pose = _keypoints_and_pose(kp, solve, image_size, config)
    stats = pose_statistics(xyz, uv, cov, used, pose, K, localizer_score)
    mask = np.zeros(n, bool)
    mask[used] = True
    return {
        "uv": uv,
        "cov": cov,
        "score": score,
        "used": mask,
        "pose": pose,
        "found": True,
        "box": None if kp.get("box") is None else np.asarray(kp["box"], np.float64),
        "localizer_score": kp.get("localizer_score"),  # the pass used (None after the refine pass)
        "confidence": conf.decide(stats, config.confidence),
        "refined": refined,
        "keypoints_xyz": xyz,
        "nn": kp,
    }
