"""The Convert flow, client side: image -> NN `predict` -> drop unusable keypoints -> scene `solve_pnp` -> pose.

`Predictor` holds one client per service, the 3D keypoint set and the PnP settings. `predict(image, camera)`
returns the predict result of docs/formats.md:

    {"keypoints": [{"name", "uv", "cov", "score", "visible_pred", "used"}],
     "pose": {"R", "t", "frame": "T_cam_model", "method", "inliers", "reproj_err_px", "cov6", "success", ...},
     "timing_ms": {"decode", "nn", "pnp", "total"},
     "confidence": {"chi2", "dof", "p_value", "n_inliers", "inlier_fraction", "localizer_score", "score",
                    "valid", "threshold", "reasons", "fitted"}, ...}

- The keypoints come back from the NN service in the order of the keypoint-set file (the checkpoint stores the
  set's sha256 and the request carries it, so a mismatch is refused by the NN service).
- A keypoint is used for PnP when its uv is finite, its score ≥ min_score and it lies on the image
  (pnp.select_keypoints). `inliers` are indices into the full keypoint list.
- A distorted camera (keyloc/camera.py owns distortion): the photo is undistorted to the pinhole K before
  the network, because the network was trained on pinhole renders; keypoints, covariances and the pose are then
  in that undistorted image (`image_frame: "undistorted"`).
- Too few usable keypoints is a result, not an error: pose.success is false and pose.notes says why.
- `confidence` (confidence.py): the χ² of the inliers' covariance-weighted residuals, the inlier fraction and
  the localiser score of the first pass, combined with the parameters stored in the checkpoint's
  calibration["pose_confidence"] (or PredictConfig.confidence) into `valid`; "object absent" is the localiser's
  not-found reply with valid false.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from keyloc.camera import Camera, project, undistort_image
from keyloc.convert import confidence as conf
from keyloc.convert.pnp import DEFAULT_METHOD, DEFAULT_RANSAC_PX, METHODS, select_keypoints
from protocol.client import Client, RemoteError
from protocol.service import Image

DEFAULT_MIN_SCORE = 0.1


# ---------------------------------------------------------------------------------------------- PnP spec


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


# ---------------------------------------------------------------------------------------------- keypoint set


@dataclass
class KeypointSet:
    """A `keyloc.keypoints` v1 file: names and model-frame xyz (m), the set's sha256 and its mesh."""

    names: list[str]
    xyz: np.ndarray  # [K, 3] metres
    sha256: str | None
    mesh_path: Path | None
    scale_to_m: float
    path: Path | None = None


def load_keypoint_set(path: str | Path) -> KeypointSet:
    """Read a keypoint-set file with the Generate flow's reader (keyloc/keypoints.py: format,
    version, units and the canonical sha256 are checked). A relative mesh path is resolved against the current
    folder first, then the file's folder. Raises ValueError (KeypointFileError) on a bad file."""
    from keyloc.keypoints import load_keypoints

    path = Path(path)
    ks = load_keypoints(path)
    mesh_path = None
    if ks.mesh.path:
        mesh_path = Path(ks.mesh.path)
        if not mesh_path.is_absolute() and not mesh_path.exists():
            mesh_path = path.parent / mesh_path
    return KeypointSet(ks.names, ks.xyz, ks.sha256, mesh_path, float(ks.mesh.scale_to_m), path)


# ---------------------------------------------------------------------------------------------- priors


def load_prior(path: str | Path, keypoints: KeypointSet, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A `--prior FILE` (docs/formats.md) as (prior_uv [K,2] float64, prior_valid [K] bool), in the pixels of the
    image sent to the network. A pose prior is projected with the pinhole K; points behind the camera are
    invalid. Joint priors belong to articulated models and are refused here."""
    d = json.loads(Path(path).read_text())
    kind = d.get("type")
    n = len(keypoints.names)
    if kind == "pose":
        if d.get("frame", "T_cam_model") != "T_cam_model":
            raise ValueError(f"{path}: a pose prior must be in frame T_cam_model")
        R = np.asarray(d["R"], np.float64).reshape(3, 3)
        t = np.asarray(d["t"], np.float64).reshape(3)
        uv, z = project(keypoints.xyz, K, R, t)
        valid = np.isfinite(uv).all(axis=1) & (z > 0)
        return np.where(valid[:, None], uv, 0.0), valid
    if kind == "uv":
        uv = np.asarray(d["uv"], np.float64).reshape(-1, 2)
        if len(uv) != n:
            raise ValueError(f"{path}: {len(uv)} prior points for {n} keypoints")
        valid = np.isfinite(uv).all(axis=1)
        return np.where(valid[:, None], uv, 0.0), valid
    if kind == "joints":
        raise ValueError(
            f"{path}: a joint-angle prior needs an articulated (robot) model; this keypoint set is rigid"
        )
    raise ValueError(f"{path}: prior type must be 'pose', 'uv' or 'joints', got {kind!r}")


# ---------------------------------------------------------------------------------------------- predictor


# The two-stage estimator's pose (docs/guide/convert.md): RANSAC over EPnP at 5 px (occluded keypoints are the
# outliers), EPnP + ITERATIVE on the inliers, then Levenberg-Marquardt on them.
TWO_STAGE_PNP = "ransac+epnp_iterative+lm"
TWO_STAGE_RANSAC_PX = 5.0
TWO_STAGE_MIN_SCORE = 0.0


@dataclass
class PredictConfig:
    pnp: PnPSpec | None = (
        None  # None: the model's default (TWO_STAGE_PNP for two-stage models, else epnp_iterative)
    )
    mc: int | None = None  # MC-dropout passes t (1 = deterministic; None = the NN service's default, 20)
    min_score: float | None = (
        None  # None: 0 for two-stage models (RANSAC decides), DEFAULT_MIN_SCORE otherwise
    )
    refine: bool | None = (
        None  # two-stage: crop again at the box of the first pose (None: the model's choice)
    )
    cov_method: str | None = None  # NN covariance method; None = the NN service's default
    # How the image travels to the NN service. "raw" (default): 0.9 MB for 640x480 on loopback, measured ~65 ms
    # cheaper per call here than "png" (lossless, smaller; for remote links). See bench/predict.py.
    encoding: str = "raw"
    # fitted pose-confidence parameters (confidence.fit_pose_confidence); None: the checkpoint's
    # calibration["pose_confidence"], else the unfitted χ² test; False: the unfitted test whatever is stored
    # (keyloc evaluate --fit-confidence, which fits new ones)
    confidence: dict | bool | None = None


class Predictor:
    """image -> pose through the two services. Loads the model into the NN service once."""

    def __init__(
        self,
        scene_ep: str,
        nn_ep: str,
        model_path: str | Path,
        keypoints: KeypointSet,
        config: PredictConfig | None = None,
    ) -> None:
        self.scene = Client(scene_ep, name="keyloc-predict")
        self.nn = Client(nn_ep, name="keyloc-predict")
        self.keypoints = keypoints
        self.config = config or PredictConfig()
        self.model_path = str(Path(model_path).resolve())
        self.nn_args: dict = {}  # more predict args for every call (e.g. the two-stage "decoder")
        self.model_info, _ = self.nn.call("load", {"path": self.model_path})
        info = self.model_info.get("model") or {}
        self.two_stage = info.get("kind") == "two_stage"
        self.hull = np.asarray(info["geometry"]["hull_m"], np.float64) if self.two_stage else None
        if self.config.pnp is None:
            self.config.pnp = (
                PnPSpec.parse(TWO_STAGE_PNP, TWO_STAGE_RANSAC_PX) if self.two_stage else PnPSpec()
            )
        if self.config.min_score is None:
            self.config.min_score = TWO_STAGE_MIN_SCORE if self.two_stage else DEFAULT_MIN_SCORE
        if self.config.refine is None:
            self.config.refine = bool(self.two_stage and (info.get("config") or {}).get("refine"))
        stored = (info.get("calibration") or {}).get("pose_confidence")
        try:
            self.confidence_params = confidence_params(self.config.confidence, stored)
        except ValueError as e:
            where = (
                "the checkpoint's calibration"
                if self.config.confidence is None
                else "PredictConfig.confidence"
            )
            raise ValueError(f"{self.model_path}: {where}: {e}") from None

    def close(self) -> None:
        self.scene.close()
        self.nn.close()

    def __enter__(self) -> Predictor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- stages

    def nn_predict(
        self,
        image: np.ndarray,
        prior_uv: np.ndarray | None = None,
        prior_valid: np.ndarray | None = None,
        box: np.ndarray | None = None,
    ) -> dict:
        args: dict = dict(self.nn_args)
        if self.config.mc is not None:
            args["t"] = int(self.config.mc)
        if box is not None:
            args["box"] = [float(v) for v in box]
        if self.config.cov_method:
            args["method"] = self.config.cov_method  # the NN service's name for the covariance method
        if self.keypoints.sha256:
            args["keypoints_sha256"] = self.keypoints.sha256
        if self.config.encoding not in ("raw", "png", "jpeg"):
            raise ValueError(f"image encoding must be raw, png or jpeg, got {self.config.encoding!r}")
        img = np.ascontiguousarray(image)
        bufs: dict = {"image": img if self.config.encoding == "raw" else Image(img, self.config.encoding)}
        if prior_uv is not None:
            bufs["prior_uv"] = np.ascontiguousarray(prior_uv, dtype=np.float64)
            bufs["prior_valid"] = np.ascontiguousarray(
                np.ones(len(prior_uv), bool) if prior_valid is None else prior_valid, dtype=bool
            )
        result, _ = self.nn.call("predict", args, bufs)
        n = len(self.keypoints.names)
        if result.get("found") is False:
            return result  # the localiser found no object: no keypoints, reason given
        if len(result.get("keypoints", [])) != n:
            raise ValueError(
                f"the model predicts {len(result.get('keypoints', []))} keypoints, the set has {n}"
            )
        return result

    def solve(
        self, uv: np.ndarray, cov: np.ndarray, K: np.ndarray, used: np.ndarray, spec: PnPSpec | None = None
    ) -> dict:
        """solve_pnp on the used keypoints (scene service); inliers mapped back to full-list indices."""
        spec = spec or self.config.pnp
        args = {**spec.args(), "K": np.asarray(K, np.float64).tolist()}
        bufs = {"xyz": self.keypoints.xyz[used], "uv": uv[used]}
        floored = 0
        if np.all(np.isfinite(cov[used])):
            c, floored = floor_covariances(cov[used])
            bufs["cov"] = c
        try:
            pose, _ = self.scene.call("solve_pnp", args, bufs)
        except RemoteError as e:
            if e.code != "not_enough_keypoints":
                raise
            return _failed_pose(str(spec), [e.message])
        pose["inliers"] = [int(used[i]) for i in pose["inliers"]]
        pose.pop("residuals_px", None)
        if floored:
            pose.setdefault("notes", []).append(
                f"{floored} keypoint covariance(s) were not positive definite; eigenvalues floored at {COV_FLOOR_PX2:.4g} px²"
            )
        return pose

    # -- the whole flow

    def predict(
        self,
        image: np.ndarray,
        camera: Camera,
        prior_uv: np.ndarray | None = None,
        prior_valid: np.ndarray | None = None,
        decode_ms: float = 0.0,
    ) -> dict:
        t0 = time.perf_counter()
        if image.shape[:2] != (camera.height, camera.width):
            raise ValueError(
                f"image is {image.shape[1]}x{image.shape[0]} but the camera is {camera.width}x{camera.height}"
            )
        undistorted = camera.has_distortion
        if undistorted:
            image = undistort_image(image, camera)
        t1 = time.perf_counter()
        nn = self.nn_predict(image, prior_uv, prior_valid)
        t2 = time.perf_counter()
        if nn.get("found") is False:
            return self._not_found(nn, camera, undistorted, decode_ms, t0, t1, t2)
        # the refine pass crops at the caller's box and has no localiser score: the first pass's is the one
        localizer_score = nn.get("localizer_score")
        size = (camera.width, camera.height)
        uv, cov, score, used, pose = self._keypoints_and_pose(nn, camera.K, size)
        refined = False
        if self.config.refine and self.two_stage and pose.get("success"):
            from keyloc.convert.crop import box_from_hull

            box = box_from_hull(self.hull, camera.K, np.asarray(pose["R"]), np.asarray(pose["t"]))
            if box is not None:
                nn2 = self.nn_predict(image, prior_uv, prior_valid, box=box)
                if nn2.get("found") is not False:
                    nn = nn2
                    uv, cov, score, used, pose = self._keypoints_and_pose(nn, camera.K, size)
                    refined = True
        confidence = self.confidence(uv, cov, used, pose, camera.K, localizer_score)
        t3 = time.perf_counter()
        out_kps = []
        for j, k in enumerate(nn["keypoints"]):
            out_kps.append(
                {
                    "name": self.keypoints.names[j],
                    "uv": k["uv"],
                    "cov": k["cov"],
                    "score": k["score"],
                    "visible_pred": k.get("visible_pred", bool(score[j] >= self.config.min_score)),
                    "used": bool(j in set(used.tolist())),
                }
            )
        return {
            "keypoints": out_kps,
            "pose": pose,
            "found": True,
            "box": nn.get("box"),
            "box_source": "pose" if refined else nn.get("box_source"),
            "localizer_score": nn.get("localizer_score"),
            "confidence": confidence,
            "timing_ms": {
                "decode": decode_ms,
                "undistort": 1e3 * (t1 - t0),
                "nn": 1e3 * (t2 - t1),
                "pnp": 1e3 * (t3 - t2),
                "total": decode_ms + 1e3 * (t3 - t0),
            },
            "covariance": nn.get("covariance"),
            "prior_used": bool((nn.get("model") or {}).get("prior_used", prior_uv is not None)),
            "nn_timing_ms": nn.get("timing_ms"),
            "image_frame": "undistorted" if undistorted else "original",
            "K": camera.K.tolist(),
            "image_size": [camera.width, camera.height],
            "keypoints_sha256": self.keypoints.sha256,
            "model": self.model_path,
            "mc": self.config.mc,
            "min_score": self.config.min_score,
        }

    def estimate(
        self, image: np.ndarray, K: np.ndarray, image_size: tuple[int, int], spec: PnPSpec | None = None
    ) -> dict:
        """Keypoints and pose of one (undistorted) image as arrays, for evaluation: {"uv" [K, 2] (NaN when the
        localiser found nothing), "cov", "score", "used" (bool mask), "pose", "found", "box", "localizer_score",
        "confidence", "keypoints_xyz", "nn"}; with config.refine, the second pass's (the confidence takes the
        first pass's localiser score)."""
        spec = spec or self.config.pnp
        n = len(self.keypoints.names)
        nn = self.nn_predict(image)
        if nn.get("found") is False:
            return {
                "uv": np.full((n, 2), np.nan),
                # finite and huge: no keypoint, so it lies outside every Mahalanobis radius (precision@s)
                "cov": np.broadcast_to(np.eye(2) * 1e12, (n, 2, 2)).copy(),
                "score": np.zeros(n),
                "used": np.zeros(n, bool),
                "pose": _failed_pose(str(spec), [nn.get("reason") or "not found"]),
                "found": False,
                "box": None,
                "localizer_score": nn.get("localizer_score"),
                "confidence": self.confidence_not_found(nn),
                "keypoints_xyz": self.keypoints.xyz,
                "nn": nn,
            }
        localizer_score = nn.get("localizer_score")
        uv, cov, score, used, pose = self._keypoints_and_pose(nn, K, image_size, spec)
        if self.config.refine and self.two_stage and pose.get("success"):
            from keyloc.convert.crop import box_from_hull

            box = box_from_hull(self.hull, K, np.asarray(pose["R"]), np.asarray(pose["t"]))
            if box is not None:
                nn2 = self.nn_predict(image, box=box)
                if nn2.get("found") is not False:
                    nn = nn2
                    uv, cov, score, used, pose = self._keypoints_and_pose(nn, K, image_size, spec)
        mask = np.zeros(n, bool)
        mask[used] = True
        return {
            "uv": uv,
            "cov": cov,
            "score": score,
            "used": mask,
            "pose": pose,
            "found": True,
            "box": None if nn.get("box") is None else np.asarray(nn["box"], np.float64),
            "localizer_score": nn.get("localizer_score"),
            "confidence": self.confidence(uv, cov, used, pose, K, localizer_score),
            "keypoints_xyz": self.keypoints.xyz,
            "nn": nn,
        }

    def confidence(
        self,
        uv: np.ndarray,
        cov: np.ndarray,
        used: np.ndarray,
        pose: dict,
        K: np.ndarray,
        localizer_score: float | None,
    ) -> dict:
        """The result's `confidence` (confidence.py) of a pose from these keypoints; `used` indexes them (or is
        a bool mask)."""
        stats = pose_statistics(self.keypoints.xyz, uv, cov, used, pose, K, localizer_score)
        return conf.decide(stats, self.confidence_params)

    def confidence_not_found(self, nn: dict) -> dict:
        """The `confidence` when the localiser found no object: valid false, "object not found"."""
        out = conf.decide(None, self.confidence_params, found=False)
        out["localizer_score"] = nn.get("localizer_score")
        return out

    def _keypoints_and_pose(self, nn: dict, K: np.ndarray, image_size: tuple[int, int], spec=None):
        kps = nn["keypoints"]
        uv = np.array([k["uv"] for k in kps], np.float64).reshape(-1, 2)
        cov = np.array([k["cov"] for k in kps], np.float64).reshape(-1, 2, 2)
        score = np.array([k["score"] for k in kps], np.float64)
        used = select_keypoints(uv, score, self.config.min_score, image_size)
        return uv, cov, score, used, self.solve(uv, cov, K, used, spec)

    def _not_found(self, nn: dict, camera: Camera, undistorted: bool, decode_ms: float, t0, t1, t2) -> dict:
        """The result when the localiser finds no object: no keypoints, no pose, the reason."""
        reason = nn.get("reason") or "the localiser found no object"
        return {
            "keypoints": [],
            "pose": _failed_pose(str(self.config.pnp), [reason]),
            "found": False,
            "reason": reason,
            "box": None,
            "box_source": nn.get("box_source"),
            "localizer_score": nn.get("localizer_score"),
            "confidence": self.confidence_not_found(nn),
            "timing_ms": {
                "decode": decode_ms,
                "undistort": 1e3 * (t1 - t0),
                "nn": 1e3 * (t2 - t1),
                "pnp": 0.0,
                "total": decode_ms + 1e3 * (t2 - t0),
            },
            "covariance": None,
            "prior_used": False,
            "nn_timing_ms": nn.get("timing_ms"),
            "image_frame": "undistorted" if undistorted else "original",
            "K": camera.K.tolist(),
            "image_size": [camera.width, camera.height],
            "keypoints_sha256": self.keypoints.sha256,
            "model": self.model_path,
            "mc": self.config.mc,
            "min_score": self.config.min_score,
        }


def confidence_params(given: dict | bool | None, stored: dict | None) -> dict | None:
    """The pose-confidence parameters a predictor decides with: the caller's (PredictConfig.confidence; False:
    none, so the unfitted χ² test), else the model's stored ones, else None; checked by confidence.check_params
    (a ValueError names the field)."""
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


COV_FLOOR_PX2 = 1.0 / 12.0  # the variance of a uniform one-pixel quantisation error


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


def _failed_pose(method: str, notes: list[str]) -> dict:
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


def pose_arrays(pose: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t) of a result's pose, or None when it failed."""
    if not pose.get("success"):
        return None
    return np.asarray(pose["R"], np.float64), np.asarray(pose["t"], np.float64)
