"""Training the two-stage estimator from views: where the views come from, and the streaming bookkeeping.

Sources (both hand out keyloc.formats.pool.PoolView objects):
- PoolViews: a pool on disk, read lazily (PNG patches memory-mapped, decoded on use, a small LRU of decoded
  views);
- RingViews: views streamed by scene services (train_frame with kind "view"), a bounded ring; each frame id is
  taken once (a resent frame is acknowledged, not added again).

Streaming (the thesis's Unity -> Python direction): scene services ask this service for work with `lease`, render
the leased view indices and send them with `train_frame`. The LeaseTable owns the index space of the stream:
  - a lease hands out the next `n` indices (indices returned by an expired lease first);
  - an index is done when its frame arrives; a lease whose worker sends nothing for `lease_timeout_s` expires,
    and its indices that never arrived go back to the queue, so a killed scene service loses no index and no
    index is added twice;
  - per worker it records the last contact, so train_status names a worker that went silent.

TwoStageSession runs one StageLoop per stage (two threads each: compositing and training) over one source for
a wall-clock budget, and checkpoints on request.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from nn_server.two_stage import composite as CP
from nn_server.two_stage.data import PoolViews  # noqa: F401  (re-exported: the pool source lives without torch)
from nn_server.two_stage.model import StageLoop, TwoStage

DEFAULT_LEASE = 8
LEASE_TIMEOUT_S = 10.0
MAX_LANES = 4  # keypoint lanes at most: each holds a copy of the network and its gradients


class RingViews:
    """Streamed views in a bounded ring; sampling waits (returns None) until `min_fill` views arrived.

    Back-pressure: a view is fresh until a batch first uses it; with `fresh_max` fresh views waiting, the ring
    refuses more (train_frame answers accepted: false, retry_after_ms), so renderers never outrun the trainer
    on a shared machine. A batch takes fresh views first (up to half of it), the rest uniformly.
    """

    def __init__(self, capacity: int = 2048, min_fill: int = 32, fresh_max: int = 64) -> None:
        self.capacity = capacity
        self.min_fill = min_fill
        self.fresh_max = fresh_max
        self._ring: deque[list] = deque(maxlen=capacity)  # [view, uses]
        self._fresh: deque[list] = deque()
        self._lock = threading.Lock()
        self.added = 0
        self.refused = 0

    def accepting(self) -> bool:
        with self._lock:
            ok = len(self._fresh) < self.fresh_max or len(self._ring) < self.min_fill
            if not ok:
                self.refused += 1
            return ok

    def retry_after_ms(self) -> int:
        return 200

    def add(self, view) -> None:
        entry = [view, 0]
        with self._lock:
            self._ring.append(entry)
            self._fresh.append(entry)
            self.added += 1

    def __len__(self) -> int:
        with self._lock:
            return len(self._ring)

    def sample(self, rng: np.random.Generator, n: int) -> list | None:
        with self._lock:
            if len(self._ring) < self.min_fill:
                return None
            picks = []
            while self._fresh and len(picks) < (n + 1) // 2:
                e = self._fresh.popleft()
                if e[1] == 0:
                    picks.append(e)
            picks += [self._ring[int(i)] for i in rng.integers(0, len(self._ring), n - len(picks))]
            for e in picks:
                e[1] += 1
            return [e[0] for e in picks]

    def stats(self) -> dict:
        with self._lock:
            return {
                "kind": "stream",
                "views": len(self._ring),
                "capacity": self.capacity,
                "added": self.added,
                "fresh": len(self._fresh),
                "refused": self.refused,
            }


@dataclass
class Lease:
    id: str
    worker: str
    indices: list[int]
    issued_at: float
    last_contact: float


@dataclass
class WorkerInfo:
    name: str
    first_seen: float
    last_contact: float
    frames: int = 0
    leases: int = 0
    info: dict = field(default_factory=dict)


class LeaseTable:
    """The stream's index space (module doc). Thread-safe."""

    def __init__(
        self, job: dict, frames: int | None = None, lease_timeout_s: float = LEASE_TIMEOUT_S
    ) -> None:
        self.job = job
        self.frames = frames  # total indices to hand out (None: until the stream closes)
        self.lease_timeout_s = lease_timeout_s
        self.next_index = 0
        self.requeued: deque[int] = deque()
        self.leases: dict[str, Lease] = {}
        self.received: set[int] = set()
        self.workers: dict[str, WorkerInfo] = {}
        self.closed = False
        self.reassigned = 0
        self._n = 0
        self._lock = threading.Lock()

    def _expire(self, now: float) -> None:
        for lid in [k for k, le in self.leases.items() if now - le.last_contact > self.lease_timeout_s]:
            le = self.leases.pop(lid)
            back = [i for i in le.indices if i not in self.received]
            self.requeued.extend(back)
            self.reassigned += len(back)

    def lease(self, worker: str, n: int, info: dict | None = None) -> dict:
        now = time.monotonic()
        with self._lock:
            w = self.workers.get(worker)
            if w is None:
                w = self.workers[worker] = WorkerInfo(worker, now, now)
            w.last_contact = now
            if info:
                w.info.update(info)
            self._expire(now)
            if self.closed:
                return {"state": "closed", "indices": []}
            out: list[int] = []
            while self.requeued and len(out) < n:
                i = self.requeued.popleft()
                if i not in self.received:
                    out.append(i)
            while len(out) < n and (self.frames is None or self.next_index < self.frames):
                out.append(self.next_index)
                self.next_index += 1
            if not out:
                done = self.frames is not None and len(self.received) >= self.frames
                return {"state": "done" if done else "wait", "indices": [], "retry_after_ms": 500}
            self._n += 1
            lid = f"{worker}#{self._n}"
            self.leases[lid] = Lease(lid, worker, out, now, now)
            w.leases += 1
            return {"state": "open", "lease": lid, "indices": out}

    def touch(self, worker: str | None, lease_id: str | None) -> None:
        """A worker is alive (e.g. its frame was refused by back-pressure): its lease must not expire."""
        now = time.monotonic()
        with self._lock:
            w = self.workers.get(worker or "")
            if w is not None:
                w.last_contact = now
            le = self.leases.get(lease_id or "")
            if le is not None:
                le.last_contact = now

    def arrived(self, index: int, worker: str | None, lease_id: str | None) -> bool:
        """Record a frame; False when the index had already arrived (a duplicate)."""
        now = time.monotonic()
        with self._lock:
            if worker is not None:
                w = self.workers.get(worker)
                if w is None:
                    w = self.workers[worker] = WorkerInfo(worker, now, now)
                w.last_contact = now
                w.frames += 1
            le = self.leases.get(lease_id or "")
            if le is not None:
                le.last_contact = now
                if all(i in self.received or i == index for i in le.indices):
                    self.leases.pop(le.id, None)
            if index in self.received:
                return False
            self.received.add(index)
            return True

    def close(self) -> None:
        with self._lock:
            self.closed = True

    def status(self) -> dict:
        now = time.monotonic()
        with self._lock:
            return {
                "closed": self.closed,
                "frames": self.frames,
                "received": len(self.received),
                "next_index": self.next_index,
                "outstanding": sum(len(le.indices) for le in self.leases.values()),
                "reassigned": self.reassigned,
                "workers": {
                    w.name: {
                        "frames": w.frames,
                        "leases": w.leases,
                        "silent_s": now - w.last_contact,
                        **w.info,
                    }
                    for w in self.workers.values()
                },
            }


class TwoStageSession:
    """A two-stage model training from one view source for a wall-clock budget (module doc)."""

    def __init__(
        self,
        model: TwoStage,
        source,
        budget_s: float,
        backgrounds: str | None = None,
        others: list | None = None,
        batch_size: int | None = None,
        stages: tuple[str, ...] = ("keypoints", "localizer"),
        threads_after: int | None = None,
    ) -> None:
        """threads_after: cores for the keypoint stage once the localiser's (shorter) budget is used, when the two
        share this process's cores (the NN service training from a pool, with nothing else busy): it then takes
        that many batches per step, each on its own thread (StageLoop.lanes, at most MAX_LANES)."""
        self.model = model
        self.source = source
        self.budget_s = float(budget_s)
        model.budget_s = self.budget_s
        photos = CP.PhotoBank(backgrounds) if backgrounds else None
        self.backdrops = {
            "keypoints": CP.Backdrops(photos, seed=int(model.kp.np_rng.integers(1 << 30))),
            "localizer": CP.Backdrops(photos, seed=int(model.loc.np_rng.integers(1 << 30))),
        }
        self.others = others
        self.loops: dict[str, StageLoop] = {}
        self.threads_after = threads_after
        for name in stages:
            trainer = model.kp if name == "keypoints" else model.loc
            bs = batch_size or trainer.train_cfg.batch_size
            make = self._maker(name, bs)
            # the localiser converges in a fraction of the keypoint network's steps: its core then goes to the
            # keypoint network (threads_after)
            budget = self.budget_s * (model.config.localizer_budget_fraction if name == "localizer" else 1.0)
            on_step = self._on_localizer_step if name == "localizer" else None
            producer = to_batch = None
            if isinstance(source, PoolViews) and others is None:
                # a pool on disk: compositing in a process of its own (two_stage_data module doc)
                from nn_server.two_stage.data import ProducerProcess

                producer = ProducerProcess(
                    name, str(source.pool.root), model.config.to_dict(), tuple(trainer.train_cfg.target_vis),
                    int(trainer.np_rng.integers(1 << 30)), bs, backgrounds,
                )  # fmt: skip
                to_batch = model.keypoint_tensors if name == "keypoints" else model.localizer_tensors
            self.loops[name] = StageLoop(
                name, trainer, make, budget, model.elapsed_s.get(name, 0.0), on_step=on_step,
                producer=producer, to_batch=to_batch,
            )  # fmt: skip
        self.started_at: float | None = None
        self.boosted = False

    def _on_localizer_step(self, loop: StageLoop) -> None:
        # Lanes, not torch threads: a second intra-op thread barely speeds up these small convolutions
        # (measured: 5.1 steps/s with one thread or two), while a second batch on its own thread and core
        # does (Trainer.step_lanes; bench/train_two_stage.py).
        if loop.done() and self.threads_after and not self.boosted and "keypoints" in self.loops:
            self.boosted = True
            self.loops["keypoints"].lanes = max(1, min(int(self.threads_after), MAX_LANES))

    def _maker(self, name: str, bs: int):
        backdrops = self.backdrops[name]
        batch = self.model.keypoint_batch if name == "keypoints" else self.model.localizer_batch

        def make(rng: np.random.Generator):
            views = self.source.sample(rng, bs)
            if views is None:
                return None
            return batch(views, rng, backdrops, self.others)

        return make

    def start(self) -> None:
        self.started_at = time.monotonic()
        loc = self.loops.get("localizer")
        if loc is not None and loc.done():  # a resumed run whose localiser had finished
            self._on_localizer_step(loc)
        for loop in self.loops.values():
            loop.start()

    def stop(self) -> None:
        for loop in self.loops.values():
            loop.stop()
        self.sync_elapsed()

    def sync_elapsed(self) -> None:
        for name, loop in self.loops.items():
            self.model.elapsed_s[name] = loop.elapsed_s

    def running(self) -> bool:
        return any(loop.running() for loop in self.loops.values())

    def finished(self) -> bool:
        """Every stage used its budget (a sink without stages never finishes: it is stopped)."""
        return bool(self.loops) and all(loop.done() for loop in self.loops.values())

    def save(self, path) -> object:
        self.sync_elapsed()
        return self.model.save(path)

    def status(self) -> dict:
        st = {name: loop.status() for name, loop in self.loops.items()}
        err = next((s["error"] for s in st.values() if s["error"]), None)
        kp = st.get("keypoints") or next(iter(st.values()), {"step": 0, "loss": None, "steps_per_s": None})
        out = {
            "kind": "two_stage",
            "training": self.running(),
            "finished": self.finished(),
            "stages": st,
            "source": self.source.stats(),
            "error": err,
            # the single-model fields older clients read
            "step": kp["step"],
            "loss": kp["loss"],
            "steps_per_s": kp["steps_per_s"],
        }
        return out
