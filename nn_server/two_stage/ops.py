"""The NN service's two-stage estimator (nn_server/two_stage/model.py) as its served model: built by load from a
two-stage config or checkpoint; train_start / train_stop over a pool on disk or a stream of views from scene
services (lease, train_frame with kind "view"); predict (localiser -> crop -> MC-dropout keypoints); save.
Thin adapters; fields: PROTOCOL.md.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from keyloc.convert.two_stage import predict_reply
from keyloc.decode import DECODERS
from nn_server.served import ServedModel, Streams, no_stream, stream_job
from nn_server.two_stage.model import ObjectGeometry, TwoStage, TwoStageConfig
from nn_server.two_stage.session import PoolViews, RingViews, TwoStageSession
from protocol import validate as V
from protocol.errors import OpError

MAX_MINUTES = 7 * 24 * 60
MAX_INSTANCES = 64  # predict's max_instances at most


def _bad(field: str, message: str) -> OpError:
    return OpError("bad_request", f"{field}: {message}", field)


def _str_or_none(v) -> str | None:
    return v if isinstance(v, str) else None


# ------------------------------------------------------------------------------------------------ load


def model_from_config(cfg: dict, buffers: dict | None = None) -> TwoStage:
    """A fresh two-stage model from load's `config` with kind "two_stage" (PROTOCOL.md, load); the object's hull
    is `config.object.hull_m` or the request buffer "hull_m" (float64 [N, 3])."""
    from keyloc.keypoints import KeypointFileError, from_json

    kp = cfg.get("keypoints")
    if not isinstance(kp, dict):
        raise _bad("config.keypoints", "a keyloc.keypoints object is required")
    try:
        ks = from_json(kp)
    except KeypointFileError as e:
        raise _bad("config.keypoints", str(e)) from None
    geometry = _geometry(cfg.get("object"), (buffers or {}).get("hull_m"))
    try:
        tc = TwoStageConfig.from_dict(cfg.get("two_stage"))
        return TwoStage(tc, ks.names, ks.sha256, ks.xyz, geometry, seed=int(cfg.get("seed", 0)))
    except (ValueError, TypeError) as e:
        raise _bad("config.two_stage", str(e)) from None


def _geometry(geo, hull_buffer: np.ndarray | None = None) -> ObjectGeometry:
    if not isinstance(geo, dict):
        raise _bad("config.object", "required: {diameter_m, sphere_centre_m, sphere_radius_m, hull_m}")
    if hull_buffer is not None:
        if "hull_m" in geo:
            raise _bad("hull_m", "give the hull once: config.object.hull_m or the buffer hull_m")
        hull = V.get_array({"hull_m": hull_buffer}, "hull_m", ("float64",), (None, 3))
        geo = {**geo, "hull_m": hull.tolist()}
    try:
        geometry = ObjectGeometry(
            float(geo["diameter_m"]),
            [float(v) for v in geo["sphere_centre_m"]],
            float(geo["sphere_radius_m"]),
            [[float(c) for c in p] for p in geo["hull_m"]],
        )
    except (KeyError, TypeError, ValueError) as e:
        raise _bad("config.object", f"malformed ({type(e).__name__}: {e})") from None
    if not 1e-3 <= geometry.diameter_m <= 20.0:
        raise _bad("config.object", f"diameter_m {geometry.diameter_m} m is outside 1 mm - 20 m (units?)")
    return geometry


def model_info(m: TwoStage) -> dict:
    return {
        "kind": "two_stage",
        "name": "two_stage",
        "keypoint_model": m.kp.model_cfg.name,
        "localizer_model": m.loc.model_cfg.name,
        "config": m.config.to_dict(),
        "num_keypoints": m.kp.model.num_keypoints,
        "keypoint_names": m.keypoint_names,
        "keypoints_sha256": m.keypoints_sha256,
        "step": m.kp.step_count,
        "localizer_step": m.loc.step_count,
        "elapsed_s": dict(m.elapsed_s),
        "budget_s": m.budget_s,
        # the hull is the load reply's buffer "hull_m" (it may be larger than a header), here only its size
        "geometry": {
            **{k: v for k, v in m.geometry.to_dict().items() if k != "hull_m"},
            "hull_vertices": len(m.geometry.hull_m),
        },  # fmt: skip
        "calibration": dict(m.kp.calibration),
        "device": str(m.kp.device),
        "uses_priors": bool(m.kp.model.uses_priors),
    }


def view_from_args(args: dict, buffers: dict, k: int):
    """A PoolView from a train_frame with kind "view" (PROTOCOL.md)."""
    from keyloc.formats.pool import PoolView

    rgba = V.get_array(buffers, "rgba", ("uint8",), (None, None, 4))
    origin = V.get_matrix(args, "origin", (2,))
    size = V.get_matrix(args, "image_size", (2,))
    uv = V.get_matrix(args, "uv", (k, 2))
    z = V.get_matrix(args, "z", (k,), default=np.ones(k))
    vis_raw = args.get("vis")
    if (
        not isinstance(vis_raw, list)
        or len(vis_raw) != k
        or not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 4 for v in vis_raw)
    ):
        raise _bad("vis", f"must be {k} integer visibility codes 0..4")
    box = V.get_matrix(args, "box", (4,))
    return PoolView(
        index=V.get_int(args, "index", lo=0),
        rgba=np.ascontiguousarray(rgba),
        origin=(int(origin[0]), int(origin[1])),
        image_size=(int(size[0]), int(size[1])),
        K=V.get_K(args),
        R=V.get_rotation(args, "R", tol=1e-5),
        t=V.get_matrix(args, "t", (3,)),
        uv=uv,
        z=z,
        vis=np.asarray(vis_raw, np.int64),
        box=box,
        px_count=V.get_int(args, "px_count", int((rgba[..., 3] > 0).sum()), lo=0),
    )


def _stages(args: dict, source: str) -> list:
    stages = args.get("stages", ["keypoints", "localizer"])
    if not isinstance(stages, list) or any(s not in ("keypoints", "localizer") for s in stages):
        raise _bad("stages", "must be a list of 'keypoints' and/or 'localizer' ([]: a sink, for benchmarks)")
    if not stages and source != "stream":
        raise _bad("stages", "an empty list (a sink that trains nothing) needs source 'stream'")
    return stages


def _pool_views(args: dict, keypoints_sha256: str) -> PoolViews:
    from keyloc.formats.pool import PoolError

    path = V.get_str(args, "pool")
    try:
        return PoolViews(path, keypoints_sha256=keypoints_sha256)
    except PoolError as e:
        raise _bad("pool", str(e)) from None


# ------------------------------------------------------------------------------------------------ the model


class TwoStageModel(ServedModel):
    """The two-stage model, its training session and its view ring (the stream's lease table: `streams`)."""

    kind = "two_stage"

    def __init__(self, model: TwoStage, streams: Streams) -> None:
        super().__init__(streams)
        self.model = model
        self.lock = threading.RLock()
        self.session: TwoStageSession | None = None
        self.ring: RingViews | None = None

    @classmethod
    def from_config(cls, cfg: dict, streams: Streams, buffers: dict | None = None) -> TwoStageModel:
        return cls(model_from_config(cfg, buffers), streams)

    def info(self) -> dict:
        return model_info(self.model)

    def info_buffers(self) -> dict:
        # the hull travels as a buffer: a scanned mesh's (2,365 vertices for the LM-O duck) is larger than a
        # JSON header may be (PROTOCOL.md, section 4)
        return {"hull_m": np.ascontiguousarray(self.model.geometry.hull_m, dtype=np.float64).reshape(-1, 3)}

    def uses_priors(self) -> bool:
        return self.model.kp.model.uses_priors

    def start(self) -> None:
        """Nothing runs until train_start."""

    def close(self, timeout: float = 30.0) -> None:
        with self.lock:
            if self.session is not None:
                self.session.stop()
            self.session = None
            self.ring = None

    # ----- training

    def train_start(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        with self.lock:
            m = self.model
            if self.session is not None and self.session.running():
                return {"started": False, "already_running": True, "status": self.session.status()}, {}
            minutes = V.get_float(args, "minutes", lo=1e-3, hi=MAX_MINUTES)
            source = V.get_str(args, "source", choices=("pool", "stream"))
            stages = _stages(args, source)
            backgrounds = args.get("backgrounds")
            if backgrounds is not None:
                backgrounds = V.get_str(args, "backgrounds")
            if source == "pool":
                src = _pool_views(args, m.keypoints_sha256)
            else:
                src = self._open_view_stream(args, stages)
            threads = V.get_int(args, "threads", 1, lo=1, hi=256)
            try:
                session = TwoStageSession(
                    m,
                    src,
                    minutes * 60.0,
                    backgrounds=backgrounds,
                    stages=tuple(stages),
                    threads_after=threads,
                )
            except ValueError as e:
                raise _bad("backgrounds", str(e)) from None
            self.session = session
            session.start()
            return {"started": True, "status": session.status()}, {}

    def _open_view_stream(self, args: dict, stages: list) -> RingViews:
        """train_start with source "stream": a ring for the views, a stream for scene services to lease."""
        job, frames = stream_job(args, self.model.keypoints_sha256, always_check=True)
        cap = V.get_int(args, "ring_capacity", 2048, lo=8, hi=1_000_000)
        fill = V.get_int(args, "min_fill", 32, lo=1, hi=cap)
        timeout = V.get_float(args, "lease_timeout_s", 10.0, lo=0.5, hi=3600.0)
        # a sink (no stage) never samples, so it must not throttle the renderers
        self.ring = RingViews(cap, fill, fresh_max=64 if stages else 1 << 62)
        self.streams.open({**job, "kind": "view"}, frames, timeout)
        return self.ring

    def train_stop(self) -> dict:
        with self.lock:
            self.streams.close()
            if self.session is None:
                return {"stopped": self.streams.table is not None, "status": None}
            self.session.stop()
            return {"stopped": True, "status": self.session.status()}

    def finished(self) -> bool:
        s = self.session
        return s is not None and s.finished()

    def train_status(self, args: dict) -> dict:
        s = self.session
        if s is None:
            return {"model": model_info(self.model), "training": False, "step": self.model.kp.step_count}
        st = s.status()
        st["model"] = model_info(s.model)
        stream = self.streams.status()
        if stream is not None:
            st["stream"] = stream
        return st

    def train_frame(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        if V.get_str(args, "kind", "frame", choices=("frame", "view")) != "view":
            raise _bad(
                "kind", "the two-stage model trains from views (kind 'view') or from a pool (train_start)"
            )
        return self._train_view(args, buffers)

    def _train_view(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        """train_frame with kind "view": a pool view streamed by a scene service, into the view ring."""
        s, ring, table = self.session, self.ring, self.streams.table
        if s is None or ring is None or table is None:
            raise no_stream()
        m = s.model
        view = view_from_args(args, buffers, m.kp.model.num_keypoints)
        sha = args.get("keypoints_sha256")
        if sha and sha != m.keypoints_sha256:
            raise _bad("keypoints_sha256", "does not match the model's keypoint set")
        worker, lease = _str_or_none(args.get("worker")), _str_or_none(args.get("lease"))
        if not ring.accepting():
            table.touch(worker, lease)
            return {
                "accepted": False,
                "duplicate": False,
                "retry_after_ms": ring.retry_after_ms(),
                "index": view.index,
            }, {}
        new = table.arrived(view.index, worker, lease)
        if new:
            ring.add(view)
        return {
            "accepted": True,
            "duplicate": not new,
            "index": view.index,
            "step": m.kp.step_count,
            "ring": len(ring),
        }, {}

    # ----- checkpoints

    def save(self, path: Path, args: dict) -> dict:
        m = self.model
        try:
            # the step is read under the locks the file is written under (they are re-entrant): training
            # goes on meanwhile, and the reply names the step inside the file
            with m.kp.lock, m.loc.lock:
                written = self.session.save(path) if self.session is not None else m.save(path)
                step = m.kp.step_count
        except OSError as e:
            raise _bad("path", f"cannot write {path}: {e}") from None
        return {"path": str(written), "step": step, "bytes": written.stat().st_size}

    # ----- predict

    def predict(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        m = self.model
        image, box = _predict_inputs(args, buffers, m)
        t = V.get_int(args, "t", 20, lo=1, hi=256)
        seed = V.get_int(args, "seed", 0, lo=0)
        decoder = V.get_str(args, "decoder", m.config.decoder, choices=DECODERS)
        calibrated = V.get_bool(args, "calibrated", True)
        max_instances = V.get_int(args, "max_instances", 0, lo=0, hi=MAX_INSTANCES)
        if max_instances and box is not None:
            raise _bad("max_instances", "detects instances with the localiser: not with a caller's box")
        t0 = time.perf_counter()
        with m.kp.lock, m.loc.lock:
            instances = None
            if max_instances:
                # every instance's box; the keypoints of the best one (a caller crops the others with their box)
                instances, best = m.detect(image, max_instances)
                box = np.asarray(instances[0]["box"], np.float64) if instances else None
            t_loc = time.perf_counter()
            if instances == []:
                r = m.not_found(best, (t_loc - t0) * 1e3)
            else:
                r = m.predict(image, box, t=t, seed=seed, decoder=decoder, calibrated=calibrated)
        if instances:
            r["box_source"], r["localizer_score"] = "localizer", instances[0]["score"]
            r["timing_ms"]["localizer"] = 1e3 * (t_loc - t0)
        info = {"name": "two_stage", "step": m.kp.step_count, "keypoints_sha256": m.keypoints_sha256}
        res = predict_reply(r, info, m.keypoint_names, t, seed)
        if instances is not None:
            res["instances"] = [
                {"score": float(d["score"]), "box": [float(v) for v in d["box"]]} for d in instances
            ]
        timing = dict(r["timing_ms"])
        timing["total"] = 1e3 * (time.perf_counter() - t0)
        res["timing_ms"] = timing
        return res, {}


def _predict_inputs(args: dict, buffers: dict, m: TwoStage) -> tuple[np.ndarray, np.ndarray | None]:
    image = V.get_image(buffers, "image")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise _bad("image", f"must be at least 8x8 pixels, got {image.shape[1]}x{image.shape[0]}")
    box = V.get_matrix(args, "box", (4,), default=None)
    if box is not None and (box[2] <= box[0] or box[3] <= box[1]):
        raise _bad("box", "must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0")
    sha = V.get_str(args, "keypoints_sha256", "")
    if sha and sha != m.keypoints_sha256:
        raise _bad("keypoints_sha256", f"the model was trained for keypoint set {m.keypoints_sha256}")
    return np.ascontiguousarray(image), box
