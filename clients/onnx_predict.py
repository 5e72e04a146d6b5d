"""The two-stage estimator on onnxruntime, without torch: `keyloc predict --runtime onnx --model DIR`.

DIR is what `keyloc export` writes (nn_server/export.py; docs/formats.md "ONNX export"): localizer.onnx,
keypoints_prefix.onnx, keypoints_head.onnx and keyloc_onnx.json (read and checked by keyloc/formats/onnx.py).
The rules around the networks are the core package's numpy functions that nn_server/two_stage/model.py applies too,
so that no nn_server module (which imports torch) is needed:

- the localiser's resize and warp (keyloc.affine.resize_affine, warp) and decode
  (keyloc.decode.decode_centres, the numpy twin of nets.centernet.decode_centres);
- the crop rule and its inverse (keyloc.affine.crop_affine_for_box, crop_to_image);
- the per-pass decoders (keyloc.decode.decode_softmax: dark, local, softargmax) and the mixture covariance
  (keyloc.decode.softmax_mixture), times the calibration scale (global, or per score bin: binned_scale).

tests/test_onnx_export.py holds the localiser decode to its torch twin and keypoints within 1e-3 px of
TwoStage.predict's. MC dropout draws its masks with numpy (seeded by `seed`), not with torch's generators:
t > 1 gives other (equally distributed) samples than the torch path; t = 1 is the same computation.

OnnxPredictor is the service Predictor (clients/predictor.py) with its two service calls replaced by
onnxruntime and an in-process solve_pnp, so results have the same schema and the same PnP as the service path.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from clients.predictor import PredictConfig, Predictor
from keyloc.affine import crop_affine_for_box, resize_affine, warp
from keyloc.convert.estimate import (
    TWO_STAGE_MIN_SCORE,
    PnPSpec,
    confidence_params,
    solve_in_process,
    two_stage_spec,
)
from keyloc.convert.two_stage import TwoStageFlow, predict_reply
from keyloc.decode import binned_scale, decode_centres, decode_softmax, detection_to_image, softmax_mixture
from keyloc.formats.onnx import (
    FILES,
    MANIFEST,
    ExportManifest,
    OnnxModelError,
    dropout_masks,
    graph_file,
    read_manifest,
    to_nchw,
)
from keyloc.keypoints import ModelKeypoints

MAX_PASSES_PER_CALL = 32  # head passes per onnxruntime call: bounds the [t, C, h, w] mask's memory


# ------------------------------------------------------------------------------------------------- model


def _threads() -> int:
    """onnxruntime's intra-op threads: KEYLOC_THREADS when set (co-located processes, see protocol/threads.py),
    else 0 (onnxruntime's default: one per core)."""
    n = os.environ.get("KEYLOC_THREADS")
    return max(1, int(n)) if n else 0


class OnnxTwoStage(ExportManifest, TwoStageFlow):
    """The three graphs of an export folder with the rules that join them (the numpy twin of TwoStage; predict
    is TwoStageFlow's, as TwoStage's is); the manifest's fields are ExportManifest's attributes."""

    def __init__(self, folder: Path, man: dict, sessions: dict) -> None:
        super().__init__(folder, man)
        self.sessions = sessions

    @classmethod
    def load(cls, folder: str | Path, threads: int | None = None) -> OnnxTwoStage:
        """Read and check an export folder: the manifest's format and fields, each graph's sha256 and its
        inputs and outputs. OnnxModelError names the file (and field) of the first problem."""
        import onnxruntime as ort

        folder = Path(folder)
        man = read_manifest(folder)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = _threads() if threads is None else int(threads)
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3  # onnxruntime's warnings go to stderr; keyloc reports problems itself
        sessions = {}
        for key in FILES:
            path = graph_file(folder, man, key)
            try:
                sessions[key] = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
            except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf/... classes
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise OnnxModelError(f"{path}: onnxruntime cannot load it: {first}") from None
        model = cls(folder, man, sessions)
        model.check_graphs(sessions)
        return model

    # --------------------------------------------------------------------------------------------- inference

    def localizer_affine(self, image_size: tuple[int, int]) -> np.ndarray:
        w, h = image_size
        return resize_affine((h, w), self.localizer_hw)

    def localize(self, image: np.ndarray, top_k: int = 5) -> list[dict]:
        """Detections in the image, best first: {"score", "box", "centre", "size"} (TwoStage.localize)."""
        h, w = image.shape[:2]
        A = self.localizer_affine((w, h))
        x = to_nchw(warp(image, A, self.localizer_hw))
        heat, offset, size = self.sessions["localizer"].run(None, {"image": x})
        return [
            detection_to_image(A, *peak[:5]) for peak in decode_centres(heat[0], offset[0], size[0], top_k)
        ]

    def crop(self, image: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(crop uint8 [S, S, 3], A image px -> crop px) by the crop rule."""
        hw = (self.crop_size, self.crop_size)
        A = crop_affine_for_box(box, hw, self.side_scale)
        return warp(image, A, hw), A

    def logits(self, crop: np.ndarray, t: int = 20, seed: int = 0) -> np.ndarray:
        """Head logits [t, K, h, w] of one crop: t = 1 is the deterministic pass (a mask of ones), else t
        passes with dropout_masks(t, ..., p, seed)."""
        if t < 1:
            raise ValueError(f"t must be >= 1, got {t}")
        (feats,) = self.sessions["keypoints_prefix"].run(None, {"crop": to_nchw(crop)})
        if t == 1:
            masks = np.ones((1, *self.mask_shape), np.float32)
        else:
            masks = dropout_masks(t, self.mask_shape, self.p, seed)
        head = self.sessions["keypoints_head"]
        parts = [
            head.run(None, {"features": feats, "mask": masks[i : i + MAX_PASSES_PER_CALL]})[0]
            for i in range(0, t, MAX_PASSES_PER_CALL)
        ]
        return np.concatenate(parts) if len(parts) > 1 else parts[0]

    def keypoints_in_crop(
        self, crop: np.ndarray, t: int = 20, seed: int = 0, decoder: str | None = None
    ) -> dict:
        """{"uv" [K, 2] crop px, "cov" [K, 2, 2] crop px^2 (uncalibrated), "score" [K], "logits"}."""
        logits = self.logits(crop, t, seed)
        uv_t, score_t = decode_softmax(logits, self.stride, decoder or self.decoder)
        _, cov = softmax_mixture(logits, self.stride)
        return {"uv": uv_t.mean(axis=0), "cov": cov, "score": score_t.mean(axis=0), "logits": logits}

    def calibration_scale(self, score: np.ndarray) -> float | np.ndarray:
        """The covariance scale TwoStage.predict applies: per keypoint by its score's bin when the export has
        calibration_bins (keyloc.decode.binned_scale), else the global calibration_scale."""
        if self.cov_bins is not None:
            return binned_scale(score, self.cov_bins)
        return self.cov_scale if self.cov_scale else 1.0

    def info(self) -> dict:
        """The `load` reply's model info fields a Predictor reads (kind, geometry, keypoints)."""
        return {
            "kind": "two_stage",
            "name": "two_stage",
            "runtime": "onnx",
            "keypoint_names": self.keypoint_names,
            "keypoints_sha256": self.keypoints_sha256,
            "step": self.step,
            "geometry": dict(self.manifest.get("geometry") or {}),
        }


# ------------------------------------------------------------------------------------------------- predictor


class OnnxPredictor(Predictor):
    """image -> pose in this process: the service Predictor's flow (predict, estimate, the result schema) with
    the NN service's predict replaced by OnnxTwoStage and the scene service's solve_pnp by a local call.

    The base class's __init__ is not called: it connects to the two services and loads the model there."""

    def __init__(
        self, model_dir: str | Path, keypoints: ModelKeypoints, config: PredictConfig | None = None,
        threads: int | None = None, seed: int = 0,
    ) -> None:  # fmt: skip
        self.model = OnnxTwoStage.load(model_dir, threads)
        where = self.model.folder / MANIFEST
        if keypoints.sha256 and keypoints.sha256 != self.model.keypoints_sha256:
            src = keypoints.path or "the keypoint set"
            raise OnnxModelError(
                f"{where}: field keypoints.sha256 is {self.model.keypoints_sha256}, but {src} has "
                f"{keypoints.sha256}: the model was exported for another keypoint set"
            )
        if len(keypoints.names) != len(self.model.keypoint_names):
            raise OnnxModelError(
                f"{where}: field keypoints.names holds {len(self.model.keypoint_names)} keypoints, "
                f"{keypoints.path or 'the keypoint set'} {len(keypoints.names)}"
            )
        self.keypoints = keypoints
        self.config = config or PredictConfig()
        if (
            self.config.refine is None
        ):  # the refine pass the checkpoint chose on validation (keyloc_onnx.json)
            self.config.refine = bool((self.model.manifest.get("pose") or {}).get("refine", False))
        self.model_path = str(self.model.folder.resolve())
        self.nn_args: dict = {}
        self.seed = int(seed)
        self.model_info = {"model": self.model.info()}
        self.two_stage = True
        self.hull = self.model.hull_m
        if self.config.pnp is None:
            self.config.pnp = two_stage_spec()
        if self.config.min_score is None:
            self.config.min_score = TWO_STAGE_MIN_SCORE
        # the caller's parameters, else the export's fitted ones, else the unfitted χ² test (as the service's)
        try:
            self.confidence_params = confidence_params(self.config.confidence, self.model.pose_confidence)
        except ValueError as e:
            raise OnnxModelError(f"{where}: {e}") from None

    def close(self) -> None:
        self.model.sessions.clear()

    def nn_predict(
        self,
        image: np.ndarray,
        prior_uv: np.ndarray | None = None,
        prior_valid: np.ndarray | None = None,
        box: np.ndarray | None = None,
    ) -> dict:
        """The NN service's two-stage predict result (nn_server/ops_two_stage.TwoStageModel.predict), computed here.
        Priors are not used (the two-stage estimator has no prior input)."""
        m = self.model
        t = int(self.config.mc) if self.config.mc is not None else 20
        if not 1 <= t <= 256:
            raise ValueError(f"mc (t) must lie in [1, 256], got {t}")
        decoder = self.nn_args.get("decoder") or m.decoder
        t0 = time.perf_counter()
        r = m.predict(np.ascontiguousarray(image), box, t=t, seed=self.seed, decoder=decoder)
        info = {
            "name": "two_stage",
            "runtime": "onnx",
            "step": m.step,
            "keypoints_sha256": m.keypoints_sha256,
            "prior_used": False,
        }
        res = predict_reply(r, info, m.keypoint_names, t, self.seed)
        res["timing_ms"] = {**r["timing_ms"], "total": 1e3 * (time.perf_counter() - t0)}
        return res

    def solve(
        self, uv: np.ndarray, cov: np.ndarray, K: np.ndarray, used: np.ndarray, spec: PnPSpec | None = None
    ) -> dict:
        """solve_pnp on the used keypoints in this process, as the scene service runs it for Predictor.solve."""
        return solve_in_process(self.keypoints.xyz, K)(uv, cov, used, spec or self.config.pnp)
