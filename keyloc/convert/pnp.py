"""Perspective-n-Point: the pose of a rigid keypoint set from its 2D detections, on OpenCV 5.1.

`solve_pnp(xyz_model, uv, K, ...)` returns a `PnPResult`: T_cam_model = (R, t) with x_cam = R·x + t (metres),
the inlier indices, the mean reprojection error in pixels, a 6x6 pose covariance `cov6` ordered (δθ, δt)
(δθ a rotation vector in radians applied on the left in the camera frame, R ← exp([δθ]×)·R; δt in metres),
and the method that actually ran.

Methods (`method=`), and the minimum keypoint counts measured on opencv-python-headless 5.1.0 (synthetic exact
correspondences of random points in a 10 cm cube 0.4-0.7 m away, 200 random poses; "accepts" is what OpenCV lets
through without an assertion, "exact" counts poses recovered within 1e-3 degrees):

| method           | OpenCV call                                  | keyloc minimum | measured                                |
|------------------|----------------------------------------------|----------------|-----------------------------------------|
| `epnp_iterative` | EPNP, then ITERATIVE from that guess (DREAM; | 4              | exact 191/200 at 4, 200/200 from 5;     |
|                  | the default)                                 |                | coplanar points: wrong (>10°) in 42/200 |
| `iterative`      | ITERATIVE without a guess (DLT or homography | 6 (4 coplanar) | asserts "npoints >= 6" for 4-5          |
|                  | start, then LM)                              |                | non-coplanar; coplanar from 4, exact    |
| `epnp`           | EPNP                                         | 4              | accepts 4 but exact in 13/200 only      |
|                  |                                              |                | (median 2.9°); 200/200 from 5;          |
|                  |                                              |                | coplanar: wrong (>10°) in 41/200        |
| `sqpnp`          | SQPNP                                        | 3              | accepts 3, but 3 points have up to 4    |
|                  |                                              |                | poses (9/20 right); 192/200 at 4       |
| `p3p`, `ap3p`    | P3P, AP3P                                    | exactly 4      | assert "npoints == 4" otherwise; exact  |
|                  |                                              |                | 200/200; with `ransac=True`: 4 or more  |
| `ippe`           | IPPE (coplanar points only)                  | 4 coplanar     | fails on non-coplanar points            |
| `dls`, `upnp`    | EPNP (see below)                             | 4              | as `epnp`                               |

EPnP's coplanar failures come from EPnP itself (ITERATIVE refines into the wrong minimum); use `sqpnp`, `ippe` or
`iterative` for coplanar keypoints (none of them failed in those 200 scenes).

- RANSAC (`ransac=True`, cv2.solvePnPRansac with an inlier threshold of `ransac_px` pixels) accepts 4 points
  with every method above, though with 4 (or 5 for EPnP-based sampling) it cannot reject anything.
- `refine="lm"` runs cv2.solvePnPRefineLM on the inliers (OpenCV minimum 3; its rvec/tvec must be (3, 1):
  with flat (3,) arrays OpenCV 5.1 returns the guess unchanged, silently). `refine="weighted"` runs the
  covariance-weighted refinement of refine.py (needs `cov`).
- DLS and UPnP: OpenCV 5 removed SOLVEPNP_DLS and SOLVEPNP_UPNP. In OpenCV 4.x both flags already fell back to
  EPnP (the issue measured OpenCV 4.14: bit-for-bit EPnP results), which is why the thesis found EPnP, UPnP and
  DLS "exactly the same". keyloc does not implement Hesch & Roumeliotis (2011) or Penate-Sanchez et al. (2013):
  `dls` and `upnp` run EPnP, and the result's `method` says "epnp" with a note.

Below a method's minimum, solve_pnp raises PnPError("not_enough_keypoints", ...). Wrong inputs raise
PnPError("bad_request", ...); the scene service's op layer (scene_server/ops_convert.py) sends both as the wire
error of the same code. A solver that runs but finds no pose (OpenCV returns false, a non-finite pose, or
inliers behind the camera) is a domain outcome: PnPResult.success is False and R, t are None.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from keyloc.convert import refine as _refine
from keyloc.pixels import on_image

METHODS = ("epnp_iterative", "iterative", "epnp", "sqpnp", "p3p", "ap3p", "ippe", "dls", "upnp")
REFINES = (None, "lm", "weighted")
DEFAULT_METHOD = "epnp_iterative"
DEFAULT_RANSAC_PX = 8.0


class PnPError(ValueError):
    """A call solve_pnp cannot run. `code`: "bad_request" (a wrong input) or "not_enough_keypoints"; `field`: the
    argument at fault; `extra`: details (needed, got). Plain Python, so that the core needs no wire types."""

    def __init__(self, code: str, message: str, field: str | None = None, **extra: object) -> None:
        super().__init__(f"{code}: {message}" + (f" (field {field})" if field else ""))
        self.code = code
        self.message = message
        self.field = field
        self.extra = extra


_FLAGS = {
    "iterative": cv2.SOLVEPNP_ITERATIVE,
    "epnp": cv2.SOLVEPNP_EPNP,
    "sqpnp": cv2.SOLVEPNP_SQPNP,
    "p3p": cv2.SOLVEPNP_P3P,
    "ap3p": cv2.SOLVEPNP_AP3P,
    "ippe": cv2.SOLVEPNP_IPPE,
}
# Methods that OpenCV 5 no longer has; keyloc runs EPnP for them and says so.
_ALIASES = {
    "dls": "OpenCV 5 has no SOLVEPNP_DLS (OpenCV 4 ran EPnP for it); ran EPnP",
    "upnp": "OpenCV 5 has no SOLVEPNP_UPNP (OpenCV 4 ran EPnP for it); ran EPnP",
}


@dataclass
class PnPResult:
    """One PnP solution. R, t are None when success is False."""

    R: np.ndarray | None  # 3x3, T_cam_model
    t: np.ndarray | None  # 3, metres
    inliers: np.ndarray  # int64 indices into the input points
    reproj_err_px: float | None  # mean ‖uvᵢ − π(R·xᵢ + t)‖ over the inliers
    cov6: np.ndarray | None  # 6x6, (δθ rad, δt m), see module doc
    method: str  # what actually ran, e.g. "epnp_iterative", "ransac+sqpnp+weighted"
    success: bool
    requested: str = ""  # the method asked for
    notes: list[str] = field(default_factory=list)
    residuals_px: np.ndarray | None = None  # [N] per-point reprojection error, all input points

    def to_json(self) -> dict:
        """The `pose` object of the predict result (docs/formats.md), plus success/requested/notes."""
        return {
            "R": None if self.R is None else self.R.tolist(),
            "t": None if self.t is None else self.t.tolist(),
            "frame": "T_cam_model",
            "method": self.method,
            "inliers": [int(i) for i in self.inliers],
            "reproj_err_px": self.reproj_err_px,
            "cov6": None if self.cov6 is None else self.cov6.tolist(),
            "success": self.success,
            "requested": self.requested,
            "notes": list(self.notes),
        }


def select_keypoints(
    uv: np.ndarray,
    scores: np.ndarray | None = None,
    min_score: float = 0.0,
    image_size: tuple[int, int] | None = None,
    visible: np.ndarray | None = None,
    margin_px: float = 0.0,
) -> np.ndarray:
    """Indices of the keypoints to keep for PnP: finite uv, score ≥ min_score, on the image, visible.

    image_size is (width, height); a pixel-centre uv is on the image by keyloc.pixels.on_image (the image area
    spans [−0.5, W − 0.5) × [−0.5, H − 0.5), widened by margin_px).
    visible is a bool mask (e.g. the network's visible_pred); None keeps all.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    keep = np.all(np.isfinite(uv), axis=1)
    if scores is not None:
        s = np.asarray(scores, dtype=np.float64).ravel()
        keep &= np.isfinite(s) & (s >= min_score)
    if image_size is not None:
        keep &= on_image(uv, image_size[0], image_size[1], margin_px)
    if visible is not None:
        keep &= np.asarray(visible, dtype=bool).ravel()
    return np.flatnonzero(keep).astype(np.int64)


def is_coplanar(xyz: np.ndarray, ratio: float = 1e-3) -> bool:
    """OpenCV's own planarity test (cvFindExtrinsicCameraParams2): the smallest eigenvalue of the centred
    scatter matrix below `ratio` times the middle one."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    c = xyz - xyz.mean(axis=0)
    w = np.linalg.eigvalsh(c.T @ c)  # ascending
    return bool(w[1] <= 0 or w[0] / w[1] < ratio)


def min_keypoints(method: str, coplanar: bool = False, ransac: bool = False) -> int:
    """keyloc's minimum keypoint count for a method (see the table in the module doc)."""
    if method not in METHODS:
        raise PnPError("bad_request", f"unknown PnP method {method!r}; one of {list(METHODS)}", "method")
    if method == "iterative" and not ransac:
        return 4 if coplanar else 6
    if method == "sqpnp" and not ransac:
        return 3
    return 4


def _not_enough(method: str, n: int, need: int, coplanar: bool) -> PnPError:
    extra = " (6 non-coplanar or 4 coplanar)" if method == "iterative" else ""
    return PnPError(
        "not_enough_keypoints",
        f"PnP method {method} needs at least {need} keypoints{extra}, got {n}",
        "uv",
        needed=need,
        got=n,
    )


def _rt(rvec: np.ndarray, tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return R, np.asarray(tvec, dtype=np.float64).reshape(3)


def reprojection_errors(
    xyz: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    dist: np.ndarray | None = None,
) -> np.ndarray:
    """‖uvᵢ − π(K, dist, R·xᵢ + t)‖ in pixels, per point."""
    rvec, _ = cv2.Rodrigues(R)
    proj, _ = cv2.projectPoints(xyz.reshape(-1, 1, 3), rvec, t.reshape(3, 1), K, _dist(dist))
    return np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)


def _dist(dist: np.ndarray | None) -> np.ndarray:
    return np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()


def _solve_core(xyz, uv, K, dist, method):
    """One OpenCV solve (no RANSAC). Returns (ok, rvec, tvec) with (3, 1) arrays."""
    if method == "epnp_iterative":
        ok, rvec, tvec = cv2.solvePnP(xyz, uv, K, dist, flags=cv2.SOLVEPNP_EPNP)
        if not ok:
            return False, None, None
        ok, rvec, tvec = cv2.solvePnP(
            xyz, uv, K, dist, rvec.reshape(3, 1), tvec.reshape(3, 1), True, cv2.SOLVEPNP_ITERATIVE
        )
        return ok, rvec, tvec
    flag = _FLAGS["epnp" if method in _ALIASES else method]
    ok, rvec, tvec = cv2.solvePnP(xyz, uv, K, dist, flags=flag)
    return ok, rvec, tvec


def _solve_ransac(xyz, uv, K, dist, method, ransac_px, iterations, confidence):
    """solvePnPRansac; for epnp_iterative the minimal samples and inlier fit use EPnP and the inliers are then
    refined with ITERATIVE from that guess. Returns (ok, rvec, tvec, inliers)."""
    flag = _FLAGS["epnp" if method in ("epnp_iterative", *_ALIASES) else method]
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        xyz,
        uv,
        K,
        dist,
        flags=flag,
        reprojectionError=float(ransac_px),
        iterationsCount=int(iterations),
        confidence=float(confidence),
    )
    if not ok or inl is None or len(inl) < 3:
        return False, None, None, np.zeros(0, np.int64)
    inl = np.sort(inl.ravel().astype(np.int64))
    if method == "epnp_iterative" and len(inl) >= 4:
        ok, rvec, tvec = cv2.solvePnP(
            xyz[inl], uv[inl], K, dist, rvec.reshape(3, 1), tvec.reshape(3, 1), True, cv2.SOLVEPNP_ITERATIVE
        )
    return ok, rvec, tvec, inl


def solve_pnp(
    xyz_model: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None = None,
    method: str = DEFAULT_METHOD,
    ransac: bool = False,
    ransac_px: float = DEFAULT_RANSAC_PX,
    refine: str | None = None,
    cov: np.ndarray | None = None,
    ransac_iterations: int = 200,
    ransac_confidence: float = 0.999,
) -> PnPResult:
    """The pose T_cam_model of model points xyz_model [N,3] (m) seen at pixels uv [N,2] by a camera K (3x3),
    distortion dist (OpenCV's k1 k2 p1 p2 [k3 ...], or None).

    method: one of METHODS (module doc). ransac: solvePnPRansac with inlier threshold ransac_px (pixels).
    refine: None, "lm" (solvePnPRefineLM) or "weighted" (Mahalanobis, needs cov). cov: per-point 2x2 pixel
    covariances [N,2,2]; when given, cov6 is the propagated pose covariance (refine.pose_covariance), else
    cov6 comes from the residual variance (None with fewer than 4 inliers).
    """
    xyz, uv, K, cov = _checked_inputs(xyz_model, uv, K, method, ransac, refine, cov)
    d = _dist(dist)
    n = xyz.shape[0]
    notes = [_ALIASES[method]] if method in _ALIASES else []
    base = "epnp" if method in _ALIASES else method
    ran = ("ransac+" if ransac else "") + base
    fail = PnPResult(None, None, np.zeros(0, np.int64), None, None, ran, False, method, notes)
    try:
        if ransac:
            ok, rvec, tvec, inl = _solve_ransac(
                xyz, uv, K, d, method, ransac_px, ransac_iterations, ransac_confidence
            )
        else:
            ok, rvec, tvec = _solve_core(xyz, uv, K, d, method)
            inl = np.arange(n, dtype=np.int64)
    except cv2.error as e:
        fail.notes.append(f"OpenCV: {str(e).strip().splitlines()[-1]}")
        return fail
    if not ok or rvec is None or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return fail
    R, t, ran = _refined(
        xyz[inl], uv[inl], K, d, dist, rvec, tvec, refine, None if cov is None else cov[inl], ran, notes
    )
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return fail
    z = xyz[inl] @ R[2] + t[2]
    if np.any(z <= 0):
        fail.notes.append("pose puts inlier keypoints behind the camera")
        return fail
    cov6 = _refine.pose_covariance(
        xyz[inl],
        uv[inl],
        K,
        R,
        t,
        cov=None if cov is None else cov[inl],
        dist=dist,
        weighted=refine == "weighted",
    )
    err = reprojection_errors(xyz, uv, K, R, t, dist)
    return PnPResult(
        R=R,
        t=t,
        inliers=inl,
        reproj_err_px=float(err[inl].mean()),
        cov6=cov6,
        method=ran,
        success=True,
        requested=method,
        notes=notes,
        residuals_px=err,
    )


def _checked_inputs(xyz_model, uv, K, method: str, ransac: bool, refine: str | None, cov):
    """(xyz [N, 3], uv [N, 2], K, cov [N, 2, 2] or None) as float64, or PnPError naming the field at fault:
    shapes, finiteness, covariances that cannot be whitened, and each method's minimum point count."""
    xyz = np.ascontiguousarray(np.asarray(xyz_model, dtype=np.float64).reshape(-1, 3))
    uv = np.ascontiguousarray(np.asarray(uv, dtype=np.float64).reshape(-1, 2))
    K = np.asarray(K, dtype=np.float64)
    if method not in METHODS:
        raise PnPError("bad_request", f"unknown PnP method {method!r}; one of {list(METHODS)}", "method")
    if refine not in REFINES:
        raise PnPError("bad_request", f"refine must be one of {list(REFINES)}, got {refine!r}", "refine")
    if xyz.shape[0] != uv.shape[0]:
        raise PnPError("bad_request", f"xyz has {xyz.shape[0]} points but uv has {uv.shape[0]}", "uv")
    if K.shape != (3, 3):
        raise PnPError("bad_request", "K must be 3x3", "K")
    if cov is not None:
        cov = np.asarray(cov, dtype=np.float64).reshape(-1, 2, 2)
        if cov.shape[0] != xyz.shape[0]:
            raise PnPError("bad_request", f"cov has {cov.shape[0]} entries for {xyz.shape[0]} points", "cov")
        try:
            _refine.whitening_factors(cov)
        except ValueError as e:
            raise PnPError("bad_request", str(e), "cov") from None
    if refine == "weighted" and cov is None:
        raise PnPError("bad_request", "refine 'weighted' needs per-point covariances", "cov")
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(uv))):
        raise PnPError("bad_request", "points must be finite", "uv")
    n = xyz.shape[0]
    coplanar = n >= 3 and is_coplanar(xyz)
    need = min_keypoints(method, coplanar=coplanar, ransac=ransac)
    if n < need:
        raise _not_enough(method, n, need, coplanar)
    if method in ("p3p", "ap3p") and not ransac and n != 4:
        raise PnPError(
            "bad_request", f"{method} takes exactly 4 points without RANSAC, got {n}; set ransac", "method"
        )
    if method == "ippe" and not coplanar:
        raise PnPError("bad_request", "ippe needs coplanar model points", "method")
    return xyz, uv, K, cov


def _refined(xyz, uv, K, d, dist, rvec, tvec, refine: str | None, cov, ran: str, notes: list[str]):
    """(R, t, method string) after the refinement `refine` of the pose (rvec, tvec) on the inliers."""
    R, t = _rt(rvec, tvec)
    if refine == "lm":
        rv, tv = cv2.solvePnPRefineLM(xyz, uv, K, d, rvec.reshape(3, 1).copy(), tvec.reshape(3, 1).copy())
        R, t = _rt(rv, tv)
        ran += "+lm"
    elif refine == "weighted":
        res = _refine.refine_weighted(xyz, uv, K, cov, R, t, dist=dist)
        R, t = res.R, res.t
        ran += "+weighted"
        if not res.converged:
            notes.append("weighted refinement stopped at max_nfev")
    return R, t, ran
