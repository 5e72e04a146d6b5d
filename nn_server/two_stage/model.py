"""The two-stage estimator: a localiser finds the object in the whole image, a keypoint network reads a crop
around it. Both are nn_server Trainers (nn_server/trainer.py) with their own optimiser; this module holds the
rules that join them and the data that trains them.

Crop rule (one function, keyloc.affine.crop_affine_for_box, for training and inference): a square of side
`side_scale` (1.25) times the larger side of the object's amodal box, about the box centre, resized to
`crop_size` (128). In training the box is the ground truth, its side scaled by a log-uniform factor in
`scale_jitter` (0.85-1.15) and its centre shifted by up to `shift_jitter` (10 %) of the side: what an imperfect
localiser gives. At inference the box comes from the localiser (or the caller, or the box of a first pose:
`refine`), never from ground truth.

Localiser: nn_server.nets.centernet on the image resized to 160x120 (keyloc.affine.resize_affine). Its target
is the amodal box's centre and size. A few training frames hold no object (`negative_p`), so its peak score says when
the object is absent.

Keypoints: the crop network's spatial softmax per keypoint, decoded by `decoder` ("dark", "local", "softargmax";
chosen on a validation split), with MC dropout (t passes of the network's head, nn_server.uncertainty) and the
covariance of the mixture of the t softmaxes, times a calibrated scale. The numpy rules (decode_softmax,
softmax_mixture, binned_scale, the crop and its inverse) are the core package's (keyloc/decode.py,
keyloc/affine.py), which the torch-free ONNX runtime (clients/onnx_predict.py) applies too.

Training data are pool views (keyloc/formats/pool.py) composited by nn_server/two_stage/composite.py: each
draw gives a new background, new clutter and a new crop jitter.

Checkpoint: one `keyloc.ckpt` v1 file, the keypoint stage's checkpoint (so every v1 reader still finds a
keypoint network in it), with two more fields: "localizer" (the localiser stage's checkpoint dict) and
"two_stage" (TwoStageConfig, the object geometry, training time used). docs/formats.md describes it.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from keyloc.affine import (
    box_from_centre_size,  # noqa: F401  (kept importable here)
    crop_affine_for_box,
)
from keyloc.convert.two_stage import TwoStageFlow
from keyloc.decode import (
    DECODERS,  # noqa: F401  (kept importable here)
    LOCALIZER_STRIDE,
    binned_scale,
    decode_softmax,
    detection_to_image,
    softmax_mixture,
)
from nn_server import augment as G
from nn_server import checkpoint as C
from nn_server.heatmaps import HeatmapSpec
from nn_server.trainer import InputConfig, TrainConfig, Trainer
from nn_server.two_stage import composite as CP
from nn_server.two_stage.data import (  # noqa: F401  (TwoStageConfig and the defaults are re-exported)
    DEFAULT_KEYPOINT_TRAIN,
    DEFAULT_LOCALIZER_TRAIN,
    Sampler,
    TwoStageConfig,
)

KIND = "two_stage"


@dataclass
class ObjectGeometry:
    """Model-frame geometry the estimator needs at inference (metres)."""

    diameter_m: float
    sphere_centre_m: list[float]
    sphere_radius_m: float
    hull_m: list[list[float]]  # convex hull vertices: the box of a pose (refine) is their projection's box

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def box_from_pose(hull_m: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray | None:
    """keyloc.convert.crop.box_from_hull (kept under this name for callers of this module)."""
    from keyloc.convert.crop import box_from_hull

    return box_from_hull(hull_m, K, R, t)


# ------------------------------------------------------------------------------------------------- model


def _images_to_tensor(trainer: Trainer, images: np.ndarray) -> torch.Tensor:
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)
    x = x.to(trainer.device)
    return x.contiguous(memory_format=torch.channels_last) if trainer.channels_last else x.contiguous()


def _batch_tensors(trainer: Trainer, a: dict, keys: tuple[str, ...]) -> dict:
    """A trainer's batch from a Sampler's numpy arrays: "x" from a["images"], then a[key] on its device."""
    out = {"x": _images_to_tensor(trainer, a["images"])}
    out.update({k: torch.from_numpy(a[k]).to(trainer.device) for k in keys})
    return out


class TwoStage(TwoStageFlow):
    """The localiser and the keypoint network with the rules that join them (module doc)."""

    def __init__(
        self,
        config: TwoStageConfig,
        keypoint_names: list[str],
        keypoints_sha256: str,
        keypoints_xyz: np.ndarray,
        geometry: ObjectGeometry,
        seed: int = 0,
        keypoints: Trainer | None = None,
        localizer: Trainer | None = None,
    ) -> None:
        self.config = config
        self.geometry = geometry
        self.keypoints_xyz = np.asarray(keypoints_xyz, np.float64).reshape(-1, 3)
        self.composite_cfg = CP.CompositeConfig.from_dict(config.composite)
        self.sampler = Sampler(config)
        k = len(keypoint_names)
        if keypoints is None:
            mc = {**config.keypoint_model, "num_keypoints": k}
            from nn_server.nets.common import build_model

            stride = build_model(mc).stride
            keypoints = Trainer(
                mc,
                InputConfig(config.crop_size, config.crop_size, "crop", (config.side_scale - 1.0) / 2.0),
                HeatmapSpec(stride, config.sigma_cells * stride, "dark"),
                TrainConfig.from_dict({**DEFAULT_KEYPOINT_TRAIN, "seed": seed, **config.keypoint_train}),
                keypoints_sha256,
                list(keypoint_names),
            )
        if localizer is None:
            h, w = config.localizer_hw
            localizer = Trainer(
                dict(config.localizer_model),
                InputConfig(h, w, "full"),
                HeatmapSpec(LOCALIZER_STRIDE, 4.0, "argmax"),
                TrainConfig.from_dict(
                    {**DEFAULT_LOCALIZER_TRAIN, "seed": seed + 1, **config.localizer_train}
                ),
                keypoints_sha256,
                ["object"],
            )
        self.kp = keypoints
        self.loc = localizer
        self.elapsed_s = {"keypoints": 0.0, "localizer": 0.0}
        self.budget_s: float | None = None

    @property
    def keypoint_names(self) -> list[str]:
        return list(self.kp.keypoint_names)

    @property
    def keypoints_sha256(self) -> str:
        return self.kp.keypoints_sha256

    @property
    def min_score(self) -> float:
        return self.config.min_score

    @property
    def crop_hw(self) -> tuple[int, int]:
        return self.config.crop_size, self.config.crop_size

    # --------------------------------------------------------------------------------------------- data

    def keypoint_sample(self, view, rng: np.random.Generator, backdrops: CP.Backdrops, others=None):
        return self.sampler.keypoint_sample(view, rng, backdrops, others)

    def keypoint_tensors(self, a: dict) -> dict:
        """The keypoint trainer's batch from Sampler.keypoint_arrays' numpy arrays."""
        return _batch_tensors(self.kp, a, ("uv", "valid"))

    def keypoint_batch(
        self, views: list, rng: np.random.Generator, backdrops: CP.Backdrops, others=None
    ) -> dict:
        return self.keypoint_tensors(self.sampler.keypoint_arrays(views, rng, backdrops, others))

    def localizer_affine(self, image_size: tuple[int, int]) -> np.ndarray:
        return self.sampler.localizer_affine(image_size)

    def localizer_tensors(self, a: dict) -> dict:
        """The localiser trainer's batch from Sampler.localizer_arrays' numpy arrays."""
        return _batch_tensors(self.loc, a, ("centre", "size", "present"))

    def localizer_batch(
        self, views: list, rng: np.random.Generator, backdrops: CP.Backdrops, others=None
    ) -> dict:
        return self.localizer_tensors(self.sampler.localizer_arrays(views, rng, backdrops, others))

    # --------------------------------------------------------------------------------------------- inference

    def localize(self, image: np.ndarray, top_k: int = 5) -> list[dict]:
        """Detections in the image, best first: {"score", "box" (x_min, y_min, x_max, y_max), "centre", "size"}."""
        from nn_server.nets.centernet import decode_centres

        h, w = image.shape[:2]
        A = self.localizer_affine((w, h))
        x = _images_to_tensor(self.loc, G.warp(image, A, self.config.localizer_hw)[None])
        out = self.loc.forward_eval(x, bf16=False)
        return [detection_to_image(A, *peak[:5]) for peak in decode_centres(out, top_k)[0]]

    def crop(self, image: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(crop uint8 [S, S, 3], A full px -> crop px) by the crop rule (no jitter)."""
        A = crop_affine_for_box(box, self.crop_hw, self.config.side_scale)
        return G.warp(image, A, self.crop_hw), A

    def keypoints_in_crop(
        self, crop: np.ndarray, t: int = 20, seed: int = 0, decoder: str | None = None, chunk: int = 1
    ) -> dict:
        """MC-dropout keypoints of one crop: {"uv" [K, 2] crop px, "cov" [K, 2, 2] crop px^2 (uncalibrated),
        "score" [K], "logits" [t, K, h, w]}."""
        from nn_server.uncertainty.mc_dropout import deterministic_forward, mc_forward

        tr = self.kp
        x = _images_to_tensor(tr, crop[None])
        with tr.lock:
            out = deterministic_forward(tr.model, x) if t == 1 else mc_forward(tr.model, x, t, seed, chunk)
        logits = out.heatmaps[:, 0].numpy()  # [t, K, h, w]
        dec = decoder or self.config.decoder
        uv_t, score_t = decode_softmax(logits, tr.heatmap.stride, dec)  # [t, K, 2], [t, K]
        _, cov = softmax_mixture(logits, tr.heatmap.stride)
        return {"uv": uv_t.mean(axis=0), "cov": cov, "score": score_t.mean(axis=0), "logits": logits}

    def calibration_scale(self, score: np.ndarray) -> float | np.ndarray:
        """The covariance scale predict applies (calibrated=True): per keypoint by its score's bin when the
        checkpoint has calibration["softmax_bins"] (keyloc.decode.binned_scale), else the global
        calibration["scales"]["softmax"], else 1."""
        cal = self.kp.calibration
        if cal.get("softmax_bins"):
            return binned_scale(score, cal["softmax_bins"])
        if cal.get("scales", {}).get("softmax"):
            return float(cal["scales"]["softmax"])
        return 1.0

    # --------------------------------------------------------------------------------------------- checkpoint

    def checkpoint(self) -> dict:
        ck = self.kp.checkpoint()
        ck["localizer"] = self.loc.checkpoint()
        ck["two_stage"] = {
            "kind": KIND,
            "config": self.config.to_dict(),
            "geometry": self.geometry.to_dict(),
            "keypoints_xyz": self.keypoints_xyz.tolist(),
            "elapsed_s": dict(self.elapsed_s),
            "budget_s": self.budget_s,
        }
        return ck

    def save(self, path: str | Path) -> Path:
        with self.kp.lock, self.loc.lock:
            return C.save_checkpoint(path, self.checkpoint())

    @classmethod
    def from_checkpoint(cls, ck: dict | str | Path, train_overrides: dict | None = None) -> TwoStage:
        if not isinstance(ck, dict):
            ck = C.load_checkpoint(ck)
        ts = ck.get("two_stage")
        if not isinstance(ts, dict) or ts.get("kind") != KIND or "localizer" not in ck:
            raise C.CheckpointError("not a two-stage checkpoint (no 'two_stage' and 'localizer' fields)")
        kp_ck = {k: v for k, v in ck.items() if k not in ("localizer", "two_stage")}
        kp = Trainer.from_checkpoint(kp_ck, (train_overrides or {}).get("keypoints"))
        loc = Trainer.from_checkpoint(ck["localizer"], (train_overrides or {}).get("localizer"))
        g = ts["geometry"]
        model = cls(
            TwoStageConfig.from_dict(ts["config"]),
            kp.keypoint_names,
            kp.keypoints_sha256,
            np.asarray(ts["keypoints_xyz"], np.float64),
            ObjectGeometry(
                float(g["diameter_m"]), list(g["sphere_centre_m"]), float(g["sphere_radius_m"]), g["hull_m"]
            ),
            keypoints=kp,
            localizer=loc,
        )
        model.elapsed_s = {k: float(v) for k, v in (ts.get("elapsed_s") or {}).items()}
        model.budget_s = ts.get("budget_s")
        return model


def is_two_stage(ck: dict) -> bool:
    ts = ck.get("two_stage")
    return isinstance(ts, dict) and ts.get("kind") == KIND


# ------------------------------------------------------------------------------------------------- training


class StageLoop:
    """One stage's training: a producer thread composites batches into a small queue, a trainer thread steps.

    The learning rate follows the fraction of the wall-clock budget this stage has used ("cosine_time"), so the
    schedule ends when the budget does. `data_wait_s` counts the time the trainer waited for a batch.
    """

    def __init__(self, name: str, trainer: Trainer, make_batch, budget_s: float, elapsed_s: float = 0.0,
                 queue_size: int = 3, on_step=None, max_steps: int | None = None, producer=None,
                 to_batch=None) -> None:  # fmt: skip
        """make_batch(rng) -> batch, run by a producer thread; or `producer` (two_stage_data.ProducerProcess),
        whose queue holds numpy batches that `to_batch` turns into the trainer's tensors."""
        import queue

        self.name = name
        self.trainer = trainer
        self.make_batch = make_batch
        self.budget_s = float(budget_s)
        self.elapsed_s = float(elapsed_s)
        self.queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.stop_event = threading.Event()
        self.data_wait_s = 0.0
        self.step_s = 0.0
        self.steps = 0
        self.loss_ema: float | None = None
        self.history: list[tuple[int, float, float, float]] = []  # (step, seconds, loss, lr)
        self.error: str | None = None
        self.on_step = on_step
        # a step budget instead of (or before) the time budget: tests, reproducible runs
        self.max_steps = max_steps
        self.producer = producer
        self.to_batch = to_batch
        # batches per optimisation step, each on its own thread and core (Trainer.step_lanes); the session
        # raises it when another stage's core falls idle
        self.lanes = 1
        self._threads: list[threading.Thread] = []

    def done(self) -> bool:
        if self.max_steps is not None and self.steps >= self.max_steps:
            return True
        return self.elapsed_s >= self.budget_s or self.stop_event.is_set()

    def progress(self) -> float:
        p = self.elapsed_s / max(self.budget_s, 1e-9)
        if self.max_steps is not None:
            p = max(p, self.steps / max(self.max_steps, 1))
        return min(1.0, p)

    def _produce(self) -> None:
        import queue

        seed = int(self.trainer.np_rng.integers(0, 2**31 - 1))
        rng = np.random.default_rng(seed)
        while not self.done():
            try:
                batch = self.make_batch(rng)
            except Exception as e:  # a bad view or source: report it, do not spin
                self.error = f"{self.name} data: {type(e).__name__}: {e}"
                self.stop_event.set()
                return
            if batch is None:  # the source has nothing yet (a stream still filling)
                time.sleep(0.05)
                continue
            while not self.done():
                try:
                    self.queue.put(batch, timeout=0.1)
                    break
                except queue.Full:
                    continue

    def _train(self) -> None:
        import queue

        t_last = time.perf_counter()
        source = self.producer.queue if self.producer is not None else self.queue
        while not self.done():
            t0 = time.perf_counter()
            try:
                batch = self._unpack(source.get(timeout=0.1))
                if batch is None:
                    return
            except queue.Empty:
                if self.producer is not None and not self.producer.process.is_alive():
                    code = self.producer.process.exitcode
                    self.error = f"{self.name}: its producer process exited (code {code}) without a batch"
                    self.stop_event.set()
                    return
                t1 = time.perf_counter()
                if self.steps:  # waiting before the first batch is start-up, not a data stall
                    self.data_wait_s += t1 - t0
                    self.elapsed_s += t1 - t_last
                t_last = t1
                continue
            batches = [batch, *self._more_batches(source, self.lanes - 1)]
            t1 = time.perf_counter()
            if self.steps:
                self.data_wait_s += t1 - t0
            try:
                self.trainer.progress = self.progress()
                r = self.trainer.step_lanes(batches)
            except Exception as e:
                self.error = f"{self.name} step: {type(e).__name__}: {e}"
                self.stop_event.set()
                return
            t2 = time.perf_counter()
            self.step_s += t2 - t1
            self.elapsed_s += t2 - t_last
            t_last = t2
            self.steps += 1
            self.loss_ema = r["loss"] if self.loss_ema is None else 0.95 * self.loss_ema + 0.05 * r["loss"]
            if self.steps == 1 or self.steps % 10 == 0:
                self.history.append((r["step"], self.elapsed_s, r["loss"], r["lr"]))
            if self.on_step is not None:
                self.on_step(self)

    def _more_batches(self, source, n: int) -> list:
        """Up to n more batches for the other lanes, waiting briefly: a lane without data is left idle this
        step rather than holding the others back."""
        import queue

        out = []
        for _ in range(n):
            try:
                b = self._unpack(source.get(timeout=0.5))
            except queue.Empty:
                break
            if b is None:
                break
            out.append(b)
        return out

    def _unpack(self, batch):
        """A producer process's numpy batch as the trainer's tensors (to_batch), or None (and the stage stopped)
        when it carries the producer's error; a producer thread's batch as it is."""
        if self.to_batch is None:
            return batch
        if "error" in batch:
            self.error = batch["error"]
            self.stop_event.set()
            return None
        return self.to_batch(batch)

    def start(self) -> None:
        jobs = [(self._train, "train")]
        if self.producer is not None:
            self.producer.start()
        else:
            jobs.append((self._produce, "data"))
        for fn, tag in jobs:
            th = threading.Thread(target=fn, name=f"keyloc-{self.name}-{tag}", daemon=True)
            th.start()
            self._threads.append(th)
        if self.producer is not None:  # the producer process ends with the training thread
            th = threading.Thread(target=self._reap, name=f"keyloc-{self.name}-reap", daemon=True)
            th.start()

    def _reap(self) -> None:
        self._threads[0].join()
        self.producer.stop()

    def stop(self, timeout: float = 30.0) -> None:
        self.stop_event.set()
        for th in self._threads:
            th.join(timeout)
        self._threads = []
        if self.producer is not None:
            self.producer.stop()

    def join(self, timeout: float | None = None) -> None:
        for th in self._threads:
            th.join(timeout)

    def running(self) -> bool:
        return any(th.is_alive() for th in self._threads)

    def status(self) -> dict:
        return {
            "step": self.trainer.step_count,
            "steps_this_session": self.steps,
            "elapsed_s": self.elapsed_s,
            "budget_s": self.budget_s,
            "progress": self.progress(),
            "loss": self.trainer.last_loss if math.isfinite(self.trainer.last_loss) else None,
            "loss_ema": self.loss_ema,
            "lr": self.history[-1][3] if self.history else None,
            "steps_per_s": self.steps / self.step_s if self.step_s > 0 else None,
            "lanes": self.lanes,
            "data_wait_s": self.data_wait_s,
            "data_wait_fraction": self.data_wait_s / max(self.data_wait_s + self.step_s, 1e-9),
            "running": self.running(),
            "error": self.error,
        }
