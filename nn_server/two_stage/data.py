"""The data side of the two-stage estimator, without torch: its configuration, the samples that train each stage
(pool views composited into the stage's input by nn_server/two_stage/composite.py), and a producer process that makes them.

Why a process: the keypoint network trains faster with two torch threads once the localiser has finished
(measured here: 169 against 257 ms per step at batch 16), but a compositing *thread* beside two OpenMP threads in
one process stalls them (each parallel region waits for the thread it pre-empts); in a process of its own the
compositing is scheduled like any other program. Batches cross as numpy arrays over a multiprocessing queue
(keyloc's own processes on one machine; nothing from the network is unpickled).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import queue as queue_mod
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from keyloc.decode import DECODERS
from keyloc.pixels import strict_dataclass
from nn_server import augment as G
from nn_server.two_stage import composite as CP


@dataclass(frozen=True)
class TwoStageConfig:
    """Everything of the estimator that is not a weight (stored in the checkpoint's "two_stage" field)."""

    # measured here (4 min of one core, 96 px crops): L1 weight 0.02 PCK@5 0.85, 0.1 0.84, 0.5 0.59
    keypoint_model: dict = field(
        default_factory=lambda: {"name": "cropnet", "decoder": 32, "l1_weight": 0.02}
    )
    localizer_model: dict = field(default_factory=lambda: {"name": "centernet"})
    crop_size: int = (
        96  # measured here: 96 beat 128 at the same training time (1.6x the steps; PCK@5 0.76 vs 0.70)
    )
    side_scale: float = 1.25
    scale_jitter: tuple[float, float] = (0.85, 1.15)
    shift_jitter: float = 0.10
    localizer_hw: tuple[int, int] = (120, 160)
    sigma_cells: float = 1.0  # keypoint target Gaussian, in heatmap cells (measured: 1.0 beat 1.25 and 0.8)
    decoder: str = "dark"
    refine: bool = False  # predict: crop again at the box of the first pose (chosen on a validation set)
    negative_p: float = 0.03  # localiser frames without the object
    localizer_budget_fraction: float = 0.4  # of the training budget; then its core goes to the keypoint stage
    min_score: float = 0.2  # localiser peak below this: "not found"
    composite: dict = field(default_factory=dict)  # CompositeConfig fields
    keypoint_train: dict = field(default_factory=dict)  # TrainConfig overrides
    localizer_train: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {self.decoder!r}")
        if self.crop_size < 16 or self.crop_size % 4:
            raise ValueError("crop_size must be a multiple of 4, >= 16")
        if not 1.0 <= self.side_scale <= 3.0:
            raise ValueError("side_scale must lie in [1, 3]")
        CP.CompositeConfig.from_dict(self.composite)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict | None) -> TwoStageConfig:
        return strict_dataclass(cls, d)


DEFAULT_KEYPOINT_TRAIN = {
    "optimizer": "adamw",
    "lr": 5e-3,  # measured here at batch 16: 1.5e-3 PCK@5 0.76, 3e-3 0.81, 5e-3 0.82, 8e-3 0.82 (4 min, 96 px crops)
    "weight_decay": 1e-4,
    "batch_size": 16,
    "grad_clip": 5.0,
    "schedule": "cosine_time",
    "warmup_frac": 0.04,
    "min_lr_ratio": 0.01,
    "channels_last": "on",
    "augment": False,  # the composites are the augmentation
}
DEFAULT_LOCALIZER_TRAIN = {**DEFAULT_KEYPOINT_TRAIN, "lr": 2e-3}


class Sampler:
    """The samples of each stage from pool views: the crop rule with its jitter for the keypoint stage, the
    downscaled image (and a few frames without the object) for the localiser."""

    def __init__(self, config: TwoStageConfig, target_vis: tuple = (1, 2, 3, 4)) -> None:
        self.config = config
        self.composite_cfg = CP.CompositeConfig.from_dict(config.composite)
        self.target_vis = tuple(target_vis)

    @property
    def crop_hw(self) -> tuple[int, int]:
        return self.config.crop_size, self.config.crop_size

    def keypoint_sample(
        self, view, rng: np.random.Generator, backdrops: CP.Backdrops, others=None
    ) -> CP.Composite:
        c = self.config
        A = CP.crop_affine_for_box(view.box, self.crop_hw, c.side_scale, rng, c.scale_jitter, c.shift_jitter)
        return CP.composite(view, A, self.crop_hw, rng, backdrops, self.composite_cfg, others)

    def keypoint_arrays(
        self, views: list, rng: np.random.Generator, backdrops: CP.Backdrops, others=None
    ) -> dict:
        """{"images" uint8 [B, S, S, 3], "uv" float64 [B, K, 2] (crop px), "valid" bool [B, K]}."""
        comps = [self.keypoint_sample(v, rng, backdrops, others) for v in views]
        return {
            "images": np.stack([x.image for x in comps]),
            "uv": np.stack([x.uv for x in comps]),
            "valid": np.stack([np.isin(x.vis, self.target_vis) for x in comps]),
        }

    def localizer_affine(self, image_size: tuple[int, int]) -> np.ndarray:
        w, h = image_size
        return G.resize_affine((h, w), self.config.localizer_hw)

    def localizer_sample(self, view, rng: np.random.Generator, backdrops: CP.Backdrops, others=None):
        """(image, centre [2], size [2], present) in localiser input px; a negative frame has no object."""
        A = self.localizer_affine(view.image_size)
        hw = self.config.localizer_hw
        if rng.uniform() < self.config.negative_p:
            img = backdrops.background(rng, hw, self.composite_cfg.photo_p)
            return np.ascontiguousarray(img), np.zeros(2), np.ones(2), False
        c = CP.composite(view, A, hw, rng, backdrops, self.composite_cfg, others)
        centre = np.array([(c.box[0] + c.box[2]) / 2.0, (c.box[1] + c.box[3]) / 2.0])
        size = np.array([c.box[2] - c.box[0] + A[0, 0], c.box[3] - c.box[1] + A[1, 1]])
        return c.image, centre, size, True

    def localizer_arrays(
        self, views: list, rng: np.random.Generator, backdrops: CP.Backdrops, others=None
    ) -> dict:
        """{"images" uint8 [B, h, w, 3], "centre" float32 [B, 2], "size" float32 [B, 2], "present" bool [B]}."""
        items = [self.localizer_sample(v, rng, backdrops, others) for v in views]
        return {
            "images": np.stack([i[0] for i in items]),
            "centre": np.stack([i[1] for i in items]).astype(np.float32),
            "size": np.stack([i[2] for i in items]).astype(np.float32),
            "present": np.array([i[3] for i in items], bool),
        }


# ------------------------------------------------------------------------------------------------ sources


class PoolViews:
    """Views of a pool on disk (keyloc.formats.pool.Pool), with an LRU of decoded views."""

    def __init__(self, path: str, keypoints_sha256: str | None = None, cache: int = 512) -> None:
        from keyloc.formats.pool import Pool

        self.pool = Pool(path, keypoints_sha256=keypoints_sha256)
        if len(self.pool) == 0:
            from keyloc.formats.pool import PoolError

            raise PoolError(f"{path}: the pool holds no finished view yet")
        self._cache: OrderedDict[int, object] = OrderedDict()
        self._size = cache
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.pool)

    def get(self, i: int):
        with self._lock:
            v = self._cache.get(i)
            if v is not None:
                self._cache.move_to_end(i)
                return v
        v = self.pool.view(i)
        with self._lock:
            self._cache[i] = v
            while len(self._cache) > self._size:
                self._cache.popitem(last=False)
        return v

    def sample(self, rng: np.random.Generator, n: int) -> list | None:
        return [self.get(int(i)) for i in rng.integers(0, len(self.pool), n)]

    def stats(self) -> dict:
        return {
            "kind": "pool",
            "path": str(self.pool.root),
            "views": len(self.pool),
            "bytes": self.pool.nbytes(),
        }


# ------------------------------------------------------------------------------------------------ producers


def produce(stage: str, pool_path: str, config: dict, target_vis: tuple, seed: int, batch_size: int,
            backgrounds: str | None, out: mp.Queue, stop) -> None:  # fmt: skip
    """A producer process: batches of `stage` ("keypoints" or "localizer") from the pool, into `out`, until `stop`
    is set. An error is put on the queue as {"error": message}."""
    import os

    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    import cv2

    cv2.setNumThreads(1)
    try:
        views = PoolViews(pool_path)
        sampler = Sampler(TwoStageConfig.from_dict(config), target_vis)
        backdrops = CP.Backdrops(CP.PhotoBank(backgrounds) if backgrounds else None, seed=seed)
        make = sampler.keypoint_arrays if stage == "keypoints" else sampler.localizer_arrays
        rng = np.random.default_rng(seed)
        parent = os.getppid()
        while not stop.is_set() and os.getppid() == parent:  # a killed trainer leaves no producer behind
            batch = make(views.sample(rng, batch_size), rng, backdrops)
            while not stop.is_set() and os.getppid() == parent:
                try:
                    out.put(batch, timeout=0.2)
                    break
                except queue_mod.Full:
                    continue
    except Exception as e:  # reported to the trainer, which stops the stage with this message
        out.put({"error": f"{stage} producer: {type(e).__name__}: {e}"})


class ProducerProcess:
    """A spawned producer (produce()) and its bounded queue."""

    def __init__(self, stage: str, pool_path: str, config: dict, target_vis: tuple, seed: int, batch_size: int,
                 backgrounds: str | None = None, queue_size: int = 3) -> None:  # fmt: skip
        ctx = mp.get_context("spawn")
        self._lock = threading.Lock()
        self._stopped = False
        self.queue = ctx.Queue(maxsize=queue_size)
        self.stop_event = ctx.Event()
        self.process = ctx.Process(
            target=produce,
            args=(stage, pool_path, config, tuple(target_vis), seed, batch_size, backgrounds, self.queue,
                  self.stop_event),
            name=f"keyloc-{stage}-producer",
            daemon=True,
        )  # fmt: skip

    def start(self) -> None:
        self.process.start()

    def stop(self) -> None:
        """Stop the producer (idempotent, from any thread: the training thread's reaper and a caller may race)."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
        self.stop_event.set()
        for _ in range(50):  # unblock a put() waiting on a full queue, for at most about 5 s
            try:
                self.queue.get(timeout=0.1)
            except (queue_mod.Empty, OSError, ValueError, EOFError):
                if not self.process.is_alive():
                    break
        self.process.join(timeout=5.0)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=5.0)
