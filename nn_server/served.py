"""The NN service's one served model behind one interface, and the stream bookkeeping the models share.

ServedModel is what the ops in nn_server/ops.py ask of a model; there are two implementations:
- ops.SingleNetwork: one full-image or crop network trained from frames (a Trainer inside an OnlineTrainer);
- ops_two_stage.TwoStageModel: the two-stage estimator (localiser + crop keypoint network) and its training
  session over a pool or a stream of views.

Streams holds the lease table of the open stream (its index space, view_training.LeaseTable). It belongs to
the service, not to a model: a model opens a stream with train_start and records its frames' arrivals in it,
and when `load` replaces the model the stream is closed but kept, so that `lease` answers "closed" (not
"none") until a new stream opens, and train_stop / train_status still report it.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from pathlib import Path

from nn_server.two_stage.session import LeaseTable
from protocol import validate as V
from protocol.errors import OpError


def no_stream() -> OpError:
    """train_frame with kind "view" when no view stream is open (no two-stage model training from one)."""
    return OpError("not_ready", "no stream is open: train_start with source 'stream' first", "kind")


def stream_job(args: dict, keypoints_sha256: str, *, always_check: bool) -> tuple[dict, int | None]:
    """train_start's `job` and `frames` for a stream. The job's keypoint set must be the model's (a single
    network without a recorded keypoint set, always_check False, takes any job)."""
    job = args.get("job")
    if not isinstance(job, dict):
        raise OpError("bad_request", "job: a stream needs its job (what the scene services render)", "job")
    if (always_check or keypoints_sha256) and job.get("keypoints_sha256") != keypoints_sha256:
        raise OpError(
            "bad_request", "job: job.keypoints_sha256 does not match the model's keypoint set", "job"
        )
    frames = args.get("frames")
    if frames is not None:
        frames = V.get_int(args, "frames", lo=1)
    return job, frames


def _str_or_none(v) -> str | None:
    return v if isinstance(v, str) else None


class Streams:
    """The open (or last) stream's LeaseTable, shared by whichever model the service holds."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.table: LeaseTable | None = None

    def open(self, job: dict, frames: int | None, lease_timeout_s: float) -> LeaseTable:
        """A new stream (the old one closed); its job is what the scene services render (PROTOCOL.md)."""
        with self.lock:
            self.close()
            self.table = LeaseTable({**job, "job_id": f"{int(time.time() * 1e3):x}"}, frames, lease_timeout_s)
            return self.table

    def close(self) -> None:
        with self.lock:
            if self.table is not None:
                self.table.close()

    def status(self) -> dict | None:
        table = self.table
        return None if table is None else table.status()

    def frame_refused(self, args: dict) -> None:
        """A streamed frame refused by back-pressure: its worker is alive, its lease must not expire."""
        table = self.table
        if table is not None:
            table.touch(_str_or_none(args.get("worker")), _str_or_none(args.get("lease")))

    def frame_arrived(self, args: dict) -> bool:
        """Record a streamed frame in the lease table; False when its index had arrived before."""
        table = self.table
        index = args.get("index")
        if table is None or isinstance(index, bool) or not isinstance(index, int):
            return True
        return table.arrived(index, _str_or_none(args.get("worker")), _str_or_none(args.get("lease")))


class ServedModel(ABC):
    """The service's one model, as the ops see it. Replies follow PROTOCOL.md; errors are OpError."""

    kind: str

    def __init__(self, streams: Streams) -> None:
        self.streams = streams

    @abstractmethod
    def start(self) -> None:
        """Begin serving (called once the model is installed; a single network starts its training thread)."""

    @abstractmethod
    def info(self) -> dict:
        """The `model` object of the load, info and train_status replies."""

    def info_buffers(self) -> dict:
        """The buffers of the load reply beside `info()` (a two-stage model's convex hull: "hull_m")."""
        return {}

    @abstractmethod
    def uses_priors(self) -> bool:
        """Whether the keypoint network takes prior keypoints (info's `uses_priors`)."""

    @abstractmethod
    def train_frame(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        """The train_frame op (kind "frame" or "view")."""

    @abstractmethod
    def train_start(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        """The train_start op."""

    @abstractmethod
    def train_status(self, args: dict) -> dict:
        """The train_status reply."""

    def train_stop(self) -> dict:
        """The train_stop reply: the stream is closed; a model without a training session stops no more."""
        self.streams.close()
        return {"stopped": self.streams.table is not None, "status": None}

    def finished(self) -> bool:
        """True once the model's training session has used its budget (lease then closes the stream)."""
        return False

    @abstractmethod
    def predict(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        """The predict op."""

    @abstractmethod
    def save(self, path: Path, args: dict) -> dict:
        """Write a checkpoint to `path` (already checked: not *.tmp); the save reply."""

    @abstractmethod
    def close(self, timeout: float = 30.0) -> None:
        """Stop training (the model is replaced, or the service exits)."""
