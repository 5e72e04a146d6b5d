"""The two-stage estimator's flow around its networks, shared by both runtimes: the torch one
(nn_server/two_stage.TwoStage, served by nn_server/two_stage/ops.py) and the onnxruntime one
(clients/onnx_predict.OnnxTwoStage, OnnxPredictor).

TwoStageFlow.predict: image -> the localiser's box (or the caller's) -> crop -> MC-dropout keypoints -> image
px, with the calibration scale; predict_reply and predicted_keypoints: its arrays -> the NN service's predict
reply (PROTOCOL.md) and its `keypoints` and `covariance` objects. No torch here: the runtime (a subclass of
TwoStageFlow) brings the networks.
"""

from __future__ import annotations

import time

import numpy as np

from keyloc.affine import crop_to_image

VISIBLE_SCORE = 0.1  # a keypoint whose score is at least this is reported visible_pred
INSTANCE_NMS_IOU = 0.5  # two detections whose boxes overlap more than this are one instance
PEAKS_PER_INSTANCE = 3  # localiser peaks looked at per instance asked for (NMS removes some)


def select_instances(
    dets: list[dict], min_score: float, max_instances: int, nms_iou: float = INSTANCE_NMS_IOU
):
    """The instances among localiser detections (best first): those scoring at least min_score, greedily
    non-maximum suppressed (a detection is dropped when its box's IoU with a kept one exceeds nms_iou, as in
    CenterNet and DOPE's peak picking), at most max_instances of them; a box under a pixel wide or high is
    skipped."""
    from keyloc.convert.crop import box_iou

    kept: list[dict] = []
    for d in sorted(dets, key=lambda d: -d["score"]):
        if d["score"] < min_score or len(kept) >= max_instances:
            break
        b = d["box"]
        if not (b[2] > b[0] and b[3] > b[1]):
            continue  # a box under a pixel wide is no instance (and no box a caller could send back)
        if all(box_iou(b, k["box"]) <= nms_iou for k in kept):
            kept.append(d)
    return kept


class TwoStageFlow:
    """predict for a runtime that brings the networks: localize, crop, keypoints_in_crop, calibration_scale and
    min_score (the localiser score below which the object counts as absent)."""

    min_score: float

    def localize(self, image: np.ndarray, top_k: int = 5) -> list[dict]:
        raise NotImplementedError

    def crop(self, image: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def keypoints_in_crop(
        self, crop: np.ndarray, t: int = 20, seed: int = 0, decoder: str | None = None
    ) -> dict:
        raise NotImplementedError

    def calibration_scale(self, score: np.ndarray) -> float | np.ndarray:
        raise NotImplementedError

    def detect(self, image: np.ndarray, max_instances: int) -> tuple[list[dict], float]:
        """(the object's instances in the image, best first: select_instances over the localiser's peaks, each
        {"score", "box", "centre", "size"} in image px, empty when none scores min_score; the best peak's
        score)."""
        dets = self.localize(image, top_k=PEAKS_PER_INSTANCE * max_instances)
        best = max((d["score"] for d in dets), default=0.0)
        return select_instances(dets, self.min_score, max_instances), best

    def not_found(self, loc_score: float, localizer_ms: float) -> dict:
        """predict's result when the localiser's best score loc_score is below min_score."""
        return {
            "found": False,
            "reason": f"the localiser's best score {loc_score:.3f} is below {self.min_score} "
            "(object absent, or not recognisable)",
            "box": None,
            "box_source": "localizer",
            "localizer_score": loc_score,
            "timing_ms": {"localizer": localizer_ms},
        }

    def predict(
        self,
        image: np.ndarray,
        box: np.ndarray | None = None,
        t: int = 20,
        seed: int = 0,
        decoder: str | None = None,
        calibrated: bool = True,
    ) -> dict:
        """Keypoints in image px with covariances (image px^2) for one image: the caller's box, else the
        localiser's best detection. {"found", "reason", "box", "box_source", "localizer_score", "uv", "cov",
        "cov_scale", "score", "timing_ms"}; found is False (and uv absent) when the localiser's best score is
        below min_score. The covariances are scaled by calibration_scale(score) when calibrated, else by 1."""
        t0 = time.perf_counter()
        loc_score = None
        source = "caller"
        if box is None:
            dets = self.localize(image, top_k=1)
            loc_score = dets[0]["score"] if dets else 0.0
            if not dets or loc_score < self.min_score:
                return self.not_found(loc_score, 1e3 * (time.perf_counter() - t0))
            box = dets[0]["box"]
            source = "localizer"
        t1 = time.perf_counter()
        crop, A = self.crop(image, np.asarray(box, np.float64))
        r = self.keypoints_in_crop(crop, t, seed, decoder)
        uv, cov = crop_to_image(A, r["uv"], r["cov"])
        scale = self.calibration_scale(r["score"]) if calibrated else 1.0
        t2 = time.perf_counter()
        return {
            "found": True,
            "reason": None,
            "box": [float(v) for v in box],
            "box_source": source,
            "localizer_score": loc_score,
            "uv": uv,
            "cov": cov * np.reshape(scale, (-1, 1, 1)),
            "cov_scale": scale,
            "score": r["score"],
            "timing_ms": {"localizer": 1e3 * (t1 - t0), "keypoints": 1e3 * (t2 - t1)},
        }


def predict_reply(r: dict, model: dict, names: list, t: int, seed: int) -> dict:
    """The NN service's two-stage predict reply, all but timing_ms, from TwoStageFlow.predict's result r: its
    found, reason and box fields, `model` (the reply's model object), and predicted_keypoints."""
    res = {k: r[k] for k in ("found", "reason", "box", "box_source", "localizer_score")}
    res["model"] = model
    res.update(predicted_keypoints(r, names, t, seed))
    return res


def predicted_keypoints(r: dict, names: list, t: int, seed: int) -> dict:
    """The predict reply's `keypoints` (and, when the object was found, `covariance`) from
    TwoStageFlow.predict's result r, for keypoint names `names`, t MC-dropout passes and dropout seed `seed`."""
    if not r["found"]:
        return {"keypoints": []}
    sc = np.asarray(r["cov_scale"], np.float64)
    return {
        "keypoints": [
            {
                "name": names[j],
                "uv": r["uv"][j].tolist(),
                "cov": r["cov"][j].tolist(),
                "score": float(r["score"][j]),
                "visible_pred": bool(r["score"][j] >= VISIBLE_SCORE),
            }
            for j in range(len(r["uv"]))
        ],
        "covariance": {
            "method": "softmax",
            "calibrated": bool(np.any(sc != 1.0)),
            "scale": sc.tolist() if sc.ndim else float(sc),
            "t": t,
            "seed": seed,
            "units": "px^2, image frame",
        },
    }
