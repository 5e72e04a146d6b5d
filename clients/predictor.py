"""The Convert flow, client side: image -> NN `predict` -> keyloc/convert/estimate.py (selection, scene `solve_pnp`,
refine pass, confidence) -> pose.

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
from keyloc.convert import estimate as E
from keyloc.convert.estimate import (  # noqa: F401 (re-exported: the names callers of the Predictor use)
    COV_FLOOR_PX2,
    TWO_STAGE_MIN_SCORE,
    TWO_STAGE_PNP,
    TWO_STAGE_RANSAC_PX,
    PnPSpec,
    confidence_params,
    floor_covariances,
    pose_statistics,
)
from keyloc.convert.estimate import failed_pose as _failed_pose
from keyloc.keypoints import ModelKeypoints, load_model_keypoints
from protocol.client import RemoteError
from protocol.service import Image
from protocol.typed import NNClient, SceneClient

DEFAULT_MIN_SCORE = 0.1


# ---------------------------------------------------------------------------------------------- keypoint set


# the keypoint set of image -> pose (keyloc/keypoints.py); the names callers of the Predictor use
KeypointSet = ModelKeypoints
load_keypoint_set = load_model_keypoints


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
        self.scene = SceneClient(scene_ep, name="keyloc-predict")
        self.nn = NNClient(nn_ep, name="keyloc-predict")
        self.keypoints = keypoints
        self.config = config or PredictConfig()
        self.model_path = str(Path(model_path).resolve())
        self.nn_args: dict = {}  # more predict args for every call (e.g. the two-stage "decoder")
        self.model_info, loaded = self.nn.load(path=self.model_path)
        info = self.model_info.get("model") or {}
        self.two_stage = info.get("kind") == "two_stage"
        self.hull = np.asarray(loaded["hull_m"], np.float64) if self.two_stage else None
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
        max_instances: int = 0,
    ) -> dict:
        args: dict = dict(self.nn_args)
        if self.config.mc is not None:
            args["t"] = int(self.config.mc)
        if box is not None:
            args["box"] = [float(v) for v in box]
        if max_instances:
            args["max_instances"] = int(max_instances)
        if self.config.cov_method:
            args["method"] = self.config.cov_method  # the NN service's name for the covariance method
        if self.keypoints.sha256:
            args["keypoints_sha256"] = self.keypoints.sha256
        if self.config.encoding not in ("raw", "png", "jpeg"):
            raise ValueError(f"image encoding must be raw, png or jpeg, got {self.config.encoding!r}")
        img = np.ascontiguousarray(image)
        priors: dict = {}
        if prior_uv is not None:
            priors["prior_uv"] = np.ascontiguousarray(prior_uv, dtype=np.float64)
            priors["prior_valid"] = np.ascontiguousarray(
                np.ones(len(prior_uv), bool) if prior_valid is None else prior_valid, dtype=bool
            )
        result, _ = self.nn.predict(
            image=img if self.config.encoding == "raw" else Image(img, self.config.encoding), **priors, **args
        )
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
        c, floored = None, 0
        if np.all(np.isfinite(cov[used])):
            c, floored = floor_covariances(cov[used])
        try:
            pose = self.scene.solve_pnp(
                **spec.args(),
                K=np.asarray(K, np.float64).tolist(),
                xyz=self.keypoints.xyz[used],
                uv=uv[used],
                cov=c,
            )
        except RemoteError as e:
            if e.code != "not_enough_keypoints":
                raise
            return _failed_pose(str(spec), [e.message])
        pose["inliers"] = [int(used[i]) for i in pose["inliers"]]
        pose.pop("residuals_px", None)
        if floored:
            pose.setdefault("notes", []).append(E.floored_note(floored))
        return pose

    # -- the whole flow (keyloc/convert/estimate.py)

    def keypoint_prediction(
        self, image: np.ndarray, prior_uv: np.ndarray | None = None, prior_valid: np.ndarray | None = None
    ):
        """The `keypoints(box)` callable of estimate.estimate: the NN service's reply with uv, cov and score as
        arrays (a not-found reply as it is)."""

        def keypoints(box: np.ndarray | None, max_instances: int = 0) -> dict:
            more = {"max_instances": max_instances} if max_instances else {}  # (the ONNX runtime finds one)
            nn = self.nn_predict(image, prior_uv, prior_valid, box=box, **more)
            if nn.get("found") is False:
                return nn
            kps = nn["keypoints"]
            return {
                **nn,
                "uv": np.array([k["uv"] for k in kps], np.float64).reshape(-1, 2),
                "cov": np.array([k["cov"] for k in kps], np.float64).reshape(-1, 2, 2),
                "score": np.array([k["score"] for k in kps], np.float64),
            }

        return keypoints

    def estimate_config(self, spec: PnPSpec | None = None) -> E.EstimateConfig:
        return E.EstimateConfig(
            spec or self.config.pnp,
            self.config.min_score,
            bool(self.config.refine and self.two_stage),
            self.hull,
            self.confidence_params,
        )

    def estimate(
        self, image: np.ndarray, K: np.ndarray, image_size: tuple[int, int], spec: PnPSpec | None = None,
        prior_uv: np.ndarray | None = None, prior_valid: np.ndarray | None = None,
    ) -> dict:  # fmt: skip
        """Keypoints and pose of one (undistorted) image as arrays (estimate.estimate's dict), for evaluation."""
        return self._estimate(self.keypoint_prediction(image, prior_uv, prior_valid), K, image_size, spec)

    def _estimate(self, keypoints, K: np.ndarray, image_size: tuple[int, int], spec: PnPSpec | None = None):
        """estimate.estimate with these keypoints(box), the scene service's solve_pnp and this config."""
        K = np.asarray(K, np.float64)
        return E.estimate(
            keypoints,
            lambda uv, cov, used, s: self.solve(uv, cov, K, used, s),
            self.keypoints.xyz,
            K,
            image_size,
            self.estimate_config(spec),
        )

    def predict(
        self,
        image: np.ndarray,
        camera: Camera,
        prior_uv: np.ndarray | None = None,
        prior_valid: np.ndarray | None = None,
        decode_ms: float = 0.0,
    ) -> dict:
        """The predict result of docs/formats.md (module doc) of one image from this camera."""
        t0 = time.perf_counter()
        image = _pinhole_image(image, camera)
        t1 = time.perf_counter()
        return self._predict_one(self.keypoint_prediction(image, prior_uv, prior_valid), camera, prior_uv,
                                 decode_ms, t0, t1)  # fmt: skip

    def predict_instances(
        self, image: np.ndarray, camera: Camera, max_instances: int, decode_ms: float = 0.0
    ):
        """Every instance of the object in the image (at most max_instances, best first): {"instances": [the
        predict result of each], "n_instances", "timing_ms"}. One localiser pass finds them all (the predict op's
        max_instances), then each is cropped at its own box; an image without the object gives no instance."""
        t0 = time.perf_counter()
        image = _pinhole_image(image, camera)
        t1 = time.perf_counter()
        keypoints = self.keypoint_prediction(image)
        first = keypoints(None, max_instances=max_instances)
        results = []
        for i, inst in enumerate(first.get("instances") or []):

            def kps(box, i=i, inst=inst):
                if box is None and i == 0:
                    return first
                r = keypoints(inst["box"] if box is None else box)
                if box is None:  # this instance's own detection: the localiser found it
                    r.update(box_source="localizer", localizer_score=inst["score"])
                return r

            t_i = time.perf_counter()
            r = self._predict_one(kps, camera, None, decode_ms if i == 0 else 0.0, t0 if i == 0 else t_i,
                                  t1 if i == 0 else t_i)  # fmt: skip
            r["instance"] = i
            results.append(r)
        return {
            "instances": results,
            "n_instances": len(results),
            "localizer_best_score": first.get("localizer_score"),
            "timing_ms": {"total": decode_ms + 1e3 * (time.perf_counter() - t0)},
        }

    def _predict_one(
        self, keypoints, camera: Camera, prior_uv, decode_ms: float, t0: float, t1: float
    ) -> dict:
        """The predict result of one instance from its `keypoints(box)` callable (module doc)."""
        undistorted = camera.has_distortion
        nn_s = [0.0]  # time spent in the NN service's predict calls (both passes with refine)

        def timed(box: np.ndarray | None) -> dict:
            t = time.perf_counter()
            try:
                return keypoints(box)
            finally:
                nn_s[0] += time.perf_counter() - t

        est = self._estimate(timed, camera.K, (camera.width, camera.height))
        t3 = time.perf_counter()
        t2 = t1 + nn_s[0]
        nn = est["nn"]
        out = {
            "keypoints": [],
            "pose": est["pose"],
            "found": est["found"],
            "box": nn.get("box"),
            "box_source": "pose" if est["refined"] else nn.get("box_source"),
            "localizer_score": nn.get("localizer_score"),
            "confidence": est["confidence"],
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
            # the MC-dropout passes t used: --mc, else the t the NN service applied (its default, 20; 1 for a
            # model without heatmaps), as its reply's covariance reports it
            "mc": self.config.mc if self.config.mc is not None else (nn.get("covariance") or {}).get("t"),
            "min_score": self.config.min_score,
        }
        if not est["found"]:
            out["reason"] = nn.get("reason") or "the localiser found no object"
            out["pose"]["notes"] = [out["reason"]]
            out["covariance"], out["prior_used"] = None, False
            return out
        for j, k in enumerate(nn["keypoints"]):
            out["keypoints"].append(
                {
                    "name": self.keypoints.names[j],
                    "uv": k["uv"],
                    "cov": k["cov"],
                    "score": k["score"],
                    "visible_pred": k.get("visible_pred", bool(est["score"][j] >= self.config.min_score)),
                    "used": bool(est["used"][j]),
                }
            )
        return out


def _pinhole_image(image: np.ndarray, camera: Camera) -> np.ndarray:
    """The image checked against the camera's size, undistorted to its pinhole K when it has distortion."""
    if image.shape[:2] != (camera.height, camera.width):
        raise ValueError(
            f"image is {image.shape[1]}x{image.shape[0]} but the camera is {camera.width}x{camera.height}"
        )
    return undistort_image(image, camera) if camera.has_distortion else image


def pose_arrays(pose: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t) of a result's pose, or None when it failed."""
    if not pose.get("success"):
        return None
    return np.asarray(pose["R"], np.float64), np.asarray(pose["t"], np.float64)
