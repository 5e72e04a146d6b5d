"""Online training from a stream (train_frame): a bounded intake queue, the replay ring and a training thread.

submit() never blocks: a frame goes into the intake queue, or, when the queue is full, the caller is told to
retry after a while (`accepted: false, retry_after_ms`). Frames are idempotent by frame id: a frame id already
taken is acknowledged again (`duplicate: true`) without being added twice. The training thread moves intake
frames into the replay ring and, once the ring holds min_fill frames, trains on mini-batches sampled from it
(fresh frames first, see replay.py). The ring is not persisted: after a restart it refills before training.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass

import numpy as np

from nn_server.replay import ReplayRing
from nn_server.trainer import Sample, Trainer

log = logging.getLogger("keyloc.nn.online")

SEEN_IDS = 65536  # how many frame ids are remembered for idempotency


@dataclass(frozen=True)
class StreamConfig:
    ring_capacity: int = 256
    min_fill: int = 64
    fresh_max: float = 0.5
    intake_max: int = 16

    def __post_init__(self) -> None:
        if self.intake_max < 1:
            raise ValueError("intake_max must be >= 1")
        if not 1 <= self.min_fill <= self.ring_capacity:
            raise ValueError("need 1 <= min_fill <= ring_capacity")
        if not 0.0 <= self.fresh_max <= 1.0:
            raise ValueError("fresh_max must lie in [0, 1]")


class OnlineTrainer:
    def __init__(self, trainer: Trainer, cfg: StreamConfig | None = None) -> None:
        self.trainer = trainer
        self.cfg = cfg or StreamConfig()
        self.ring = ReplayRing(self.cfg.ring_capacity, self.cfg.min_fill, self.cfg.fresh_max)
        self.intake: queue.Queue[Sample] = queue.Queue(maxsize=self.cfg.intake_max)
        self._seen: OrderedDict[str, None] = OrderedDict()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.received = self.accepted = self.duplicates = self.rejected = 0
        self.fresh_ema: float | None = None
        self.loss_ema: float | None = None
        self.steps_this_session = 0
        self._step_times: deque[float] = deque(maxlen=50)
        self.history: list[tuple[int, float, float]] = []  # (step, loss, lr)
        self.error: str | None = None
        self.started_at = time.monotonic()

    # ----- intake ------------------------------------------------------------------------------------------

    def submit(self, sample: Sample) -> dict:
        """Queue a frame; returns {"accepted", "duplicate", "retry_after_ms" (when not accepted)}."""
        with self._lock:
            self.received += 1
            if sample.frame_id in self._seen:
                self.duplicates += 1
                return {"accepted": True, "duplicate": True}
            try:
                self.intake.put_nowait(sample)
            except queue.Full:
                self.rejected += 1
                return {"accepted": False, "duplicate": False, "retry_after_ms": self.retry_after_ms()}
            self._seen[sample.frame_id] = None
            if len(self._seen) > SEEN_IDS:
                self._seen.popitem(last=False)
            self.accepted += 1
            return {"accepted": True, "duplicate": False}

    def retry_after_ms(self) -> int:
        """About one training step: the time the thread needs to take the next frame off the intake."""
        st = self.step_time_s()
        return int(min(2000, max(20, 1e3 * st))) if st else 50

    def step_time_s(self) -> float | None:
        return float(np.mean(self._step_times)) if self._step_times else None

    # ----- training thread ---------------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="keyloc-train", daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _drain(self, block: bool) -> None:
        try:
            item = self.intake.get(timeout=0.05) if block else self.intake.get_nowait()
        except queue.Empty:
            return
        self.ring.add(item)
        while True:
            try:
                self.ring.add(self.intake.get_nowait())
            except queue.Empty:
                return

    def _run(self) -> None:
        t = self.trainer
        while not self._stop.is_set():
            try:
                self._drain(block=not self.ring.ready())
                if not self.ring.ready():
                    continue
                samples, n_fresh = self.ring.sample(t.train_cfg.batch_size, t.np_rng)
                t0 = time.perf_counter()
                r = t.train_on(samples)
                self._step_times.append(time.perf_counter() - t0)
                f = n_fresh / len(samples)
                self.fresh_ema = f if self.fresh_ema is None else 0.9 * self.fresh_ema + 0.1 * f
                self.loss_ema = (
                    r["loss"] if self.loss_ema is None else 0.95 * self.loss_ema + 0.05 * r["loss"]
                )
                self.history.append((r["step"], r["loss"], r["lr"]))
                self.steps_this_session += 1
            except Exception as e:  # keep the service alive; train_status reports it
                log.exception("training step failed")
                self.error = f"{type(e).__name__}: {e}"
                time.sleep(0.5)

    def status(self) -> dict:
        t = self.trainer
        st = self.step_time_s()
        return {
            "step": t.step_count,
            "steps_this_session": self.steps_this_session,
            "loss": None if np.isnan(t.last_loss) else t.last_loss,
            "loss_ema": self.loss_ema,
            "lr": self.history[-1][2] if self.history else None,
            "steps_per_s": (1.0 / st) if st else None,
            "training": bool(self.ring.ready() and self._thread is not None and self.error is None),
            "waiting_for_frames": max(0, self.cfg.min_fill - len(self.ring)),
            "frames_received": self.received,
            "frames_accepted": self.accepted,
            "frames_duplicate": self.duplicates,
            "frames_rejected": self.rejected,
            "intake": self.intake.qsize(),
            "intake_max": self.cfg.intake_max,
            "ring": self.ring.stats(),
            "fresh_fraction": self.fresh_ema,
            "error": self.error,
        }
