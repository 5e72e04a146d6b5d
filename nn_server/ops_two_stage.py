"""The NN service's ops for the two-stage estimator (nn_server/two_stage.py): load with a two-stage config,
train_start / train_stop over a pool on disk or a stream of views from scene services (lease, train_frame with
kind "view"), predict (localiser -> crop -> MC-dropout keypoints), save. Thin adapters; fields: PROTOCOL.md.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from keyloc.decode import DECODERS
from protocol import validate as V
from protocol.errors import OpError

from .two_stage import ObjectGeometry, TwoStage, TwoStageConfig
from .view_training import DEFAULT_LEASE, LeaseTable, PoolViews, RingViews, TwoStageSession

MAX_MINUTES = 7 * 24 * 60


def _bad(field: str, message: str) -> OpError:
    return OpError("bad_request", f"{field}: {message}", field)


class TwoStageState:
    """The service's two-stage model, its training session and its stream (if any)."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.model: TwoStage | None = None
        self.session: TwoStageSession | None = None
        self.ring: RingViews | None = None
        self.table: LeaseTable | None = None  # the open stream's index space (either kind of model)

    def set_model(self, model: TwoStage | None) -> None:
        with self.lock:
            if self.session is not None:
                self.session.stop()
            self.close_stream()
            self.session = None
            self.ring = None
            self.model = model

    def open_stream(self, job: dict, frames: int | None, lease_timeout_s: float) -> LeaseTable:
        self.close_stream()
        self.table = LeaseTable({**job, "job_id": f"{int(time.time() * 1e3):x}"}, frames, lease_timeout_s)
        return self.table

    def close_stream(self) -> None:
        if self.table is not None:
            self.table.close()

    def require(self) -> TwoStage:
        if self.model is None:
            raise OpError("not_ready", "no two-stage model: load one (a config or a checkpoint)", "model")
        return self.model


TS = TwoStageState()


# ------------------------------------------------------------------------------------------------ load


def model_from_config(cfg: dict) -> TwoStage:
    """A fresh two-stage model from load's `config` with kind "two_stage" (PROTOCOL.md, load)."""
    from keyloc.keypoints import KeypointFileError, from_json

    kp = cfg.get("keypoints")
    if not isinstance(kp, dict):
        raise _bad("config.keypoints", "a keyloc.keypoints object is required")
    try:
        ks = from_json(kp)
    except KeypointFileError as e:
        raise _bad("config.keypoints", str(e)) from None
    geo = cfg.get("object")
    if not isinstance(geo, dict):
        raise _bad("config.object", "required: {diameter_m, sphere_centre_m, sphere_radius_m, hull_m}")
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
    try:
        tc = TwoStageConfig.from_dict(cfg.get("two_stage"))
        return TwoStage(tc, ks.names, ks.sha256, ks.xyz, geometry, seed=int(cfg.get("seed", 0)))
    except (ValueError, TypeError) as e:
        raise _bad("config.two_stage", str(e)) from None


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
        "geometry": m.geometry.to_dict(),
        "calibration": dict(m.kp.calibration),
        "device": str(m.kp.device),
        "uses_priors": bool(m.kp.model.uses_priors),
    }


# ------------------------------------------------------------------------------------------------ training


def handle_train_start(args: dict, buffers: dict) -> tuple[dict, dict]:
    with TS.lock:
        m = TS.require()
        if TS.session is not None and TS.session.running():
            return {"started": False, "already_running": True, "status": TS.session.status()}, {}
        minutes = V.get_float(args, "minutes", lo=1e-3, hi=MAX_MINUTES)
        source = V.get_str(args, "source", choices=("pool", "stream"))
        stages = args.get("stages", ["keypoints", "localizer"])
        if not isinstance(stages, list) or any(s not in ("keypoints", "localizer") for s in stages):
            raise _bad(
                "stages", "must be a list of 'keypoints' and/or 'localizer' ([]: a sink, for benchmarks)"
            )
        if not stages and source != "stream":
            raise _bad("stages", "an empty list (a sink that trains nothing) needs source 'stream'")
        backgrounds = args.get("backgrounds")
        if backgrounds is not None:
            backgrounds = V.get_str(args, "backgrounds")
        if source == "pool":
            from keyloc.formats.pool import PoolError

            path = V.get_str(args, "pool")
            try:
                src = PoolViews(path, keypoints_sha256=m.keypoints_sha256)
            except PoolError as e:
                raise _bad("pool", str(e)) from None
        else:
            job = args.get("job")
            if not isinstance(job, dict):
                raise _bad("job", "a stream needs its job (what the scene services render)")
            if job.get("keypoints_sha256") != m.keypoints_sha256:
                raise _bad("job", "job.keypoints_sha256 does not match the model's keypoint set")
            frames = args.get("frames")
            if frames is not None:
                frames = V.get_int(args, "frames", lo=1)
            cap = V.get_int(args, "ring_capacity", 2048, lo=8, hi=1_000_000)
            fill = V.get_int(args, "min_fill", 32, lo=1, hi=cap)
            timeout = V.get_float(args, "lease_timeout_s", 10.0, lo=0.5, hi=3600.0)
            # a sink (no stage) never samples, so it must not throttle the renderers
            src = TS.ring = RingViews(cap, fill, fresh_max=64 if stages else 1 << 62)
            TS.open_stream({**job, "kind": "view"}, frames, timeout)
        threads = V.get_int(args, "threads", 1, lo=1, hi=256)
        try:
            session = TwoStageSession(
                m, src, minutes * 60.0, backgrounds=backgrounds, stages=tuple(stages), threads_after=threads
            )
        except ValueError as e:
            raise _bad("backgrounds", str(e)) from None
        TS.session = session
        session.start()
        return {"started": True, "status": session.status()}, {}


def handle_train_stop(args: dict, buffers: dict) -> tuple[dict, dict]:
    with TS.lock:
        TS.close_stream()
        if TS.session is None:
            return {"stopped": TS.table is not None, "status": None}, {}
        TS.session.stop()
        return {"stopped": True, "status": TS.session.status()}, {}


def open_frame_stream(args: dict, keypoints_sha256: str) -> tuple[dict, dict]:
    """train_start with source "stream" for a single network: scene services send full frames (kind "frame")."""
    job = args.get("job")
    if not isinstance(job, dict):
        raise _bad("job", "a stream needs its job (what the scene services render)")
    if keypoints_sha256 and job.get("keypoints_sha256") != keypoints_sha256:
        raise _bad("job", "job.keypoints_sha256 does not match the model's keypoint set")
    frames = args.get("frames")
    if frames is not None:
        frames = V.get_int(args, "frames", lo=1)
    timeout = V.get_float(args, "lease_timeout_s", 10.0, lo=0.5, hi=3600.0)
    with TS.lock:
        table = TS.open_stream({**job, "kind": "frame"}, frames, timeout)
    return {"started": True, "status": {"stream": table.status()}}, {}


def frame_refused(args: dict) -> None:
    """A streamed full frame refused by back-pressure: its worker is alive, its lease must not expire."""
    if TS.table is not None:
        w, le = args.get("worker"), args.get("lease")
        TS.table.touch(w if isinstance(w, str) else None, le if isinstance(le, str) else None)


def frame_arrived(args: dict) -> bool:
    """Record a streamed full frame in the lease table; False when its index had arrived before."""
    table = TS.table
    index = args.get("index")
    if table is None or isinstance(index, bool) or not isinstance(index, int):
        return True
    worker = args.get("worker") if isinstance(args.get("worker"), str) else None
    lease = args.get("lease") if isinstance(args.get("lease"), str) else None
    return table.arrived(index, worker, lease)


def handle_lease(args: dict, buffers: dict) -> tuple[dict, dict]:
    worker = V.get_str(args, "worker")
    n = V.get_int(args, "n", DEFAULT_LEASE, lo=1, hi=256)
    info = args.get("info") if isinstance(args.get("info"), dict) else None
    table = TS.table
    if table is None:
        return {"state": "none", "indices": [], "retry_after_ms": 1000}, {}
    if TS.session is not None and TS.session.finished():
        table.close()
    res = table.lease(worker, n, info)
    if res["state"] == "open":
        res["job"] = table.job
    return res, {}


def status_fields() -> dict | None:
    s = TS.session
    if s is None:
        return None
    st = s.status()
    st["model"] = model_info(s.model)
    if TS.table is not None:
        st["stream"] = TS.table.status()
    return st


def stream_status() -> dict | None:
    return None if TS.table is None else TS.table.status()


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


def handle_train_view(args: dict, buffers: dict) -> tuple[dict, dict]:
    """train_frame with kind "view": a pool view streamed by a scene service, into the view ring."""
    s = TS.session
    if s is None or TS.ring is None or TS.table is None:
        raise OpError("not_ready", "no stream is open: train_start with source 'stream' first", "kind")
    m = s.model
    view = view_from_args(args, buffers, m.kp.model.num_keypoints)
    sha = args.get("keypoints_sha256")
    if sha and sha != m.keypoints_sha256:
        raise _bad("keypoints_sha256", "does not match the model's keypoint set")
    worker = args.get("worker") if isinstance(args.get("worker"), str) else None
    lease = args.get("lease") if isinstance(args.get("lease"), str) else None
    if not TS.ring.accepting():
        TS.table.touch(worker, lease)
        return {
            "accepted": False,
            "duplicate": False,
            "retry_after_ms": TS.ring.retry_after_ms(),
            "index": view.index,
        }, {}
    new = TS.table.arrived(view.index, worker, lease)
    if new:
        TS.ring.add(view)
    return {
        "accepted": True,
        "duplicate": not new,
        "index": view.index,
        "step": m.kp.step_count,
        "ring": len(TS.ring),
    }, {}


# ------------------------------------------------------------------------------------------------ predict


def handle_predict(args: dict, buffers: dict) -> tuple[dict, dict]:
    m = TS.require()
    image = V.get_image(buffers, "image")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise _bad("image", f"must be at least 8x8 pixels, got {image.shape[1]}x{image.shape[0]}")
    box = V.get_matrix(args, "box", (4,), default=None)
    if box is not None and (box[2] <= box[0] or box[3] <= box[1]):
        raise _bad("box", "must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0")
    sha = V.get_str(args, "keypoints_sha256", "")
    if sha and sha != m.keypoints_sha256:
        raise _bad("keypoints_sha256", f"the model was trained for keypoint set {m.keypoints_sha256}")
    t = V.get_int(args, "t", 20, lo=1, hi=256)
    seed = V.get_int(args, "seed", 0, lo=0)
    decoder = V.get_str(args, "decoder", m.config.decoder, choices=DECODERS)
    calibrated = V.get_bool(args, "calibrated", True)
    t0 = time.perf_counter()
    with m.kp.lock, m.loc.lock:
        r = m.predict(
            np.ascontiguousarray(image), box, t=t, seed=seed, decoder=decoder, calibrated=calibrated
        )
    res: dict = {
        "found": r["found"],
        "reason": r["reason"],
        "box": r["box"],
        "box_source": r["box_source"],
        "localizer_score": r["localizer_score"],
        "model": {"name": "two_stage", "step": m.kp.step_count, "keypoints_sha256": m.keypoints_sha256},
    }
    if r["found"]:
        res["keypoints"] = [
            {
                "name": m.keypoint_names[j],
                "uv": r["uv"][j].tolist(),
                "cov": r["cov"][j].tolist(),
                "score": float(r["score"][j]),
                "visible_pred": bool(r["score"][j] >= 0.1),
            }
            for j in range(len(r["uv"]))
        ]
        sc = np.asarray(r["cov_scale"], np.float64)
        res["covariance"] = {
            "method": "softmax",
            "calibrated": bool(np.any(sc != 1.0)),
            "scale": sc.tolist() if sc.ndim else float(sc),
            "t": t,
            "seed": seed,
            "units": "px^2, image frame",
        }
    else:
        res["keypoints"] = []
    timing = dict(r["timing_ms"])
    timing["total"] = 1e3 * (time.perf_counter() - t0)
    res["timing_ms"] = timing
    return res, {}
