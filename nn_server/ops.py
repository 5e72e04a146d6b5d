"""The NN service's ops (train_frame, train_status, predict, save, load, train_start, train_stop, lease):
thin adapters over the one model the service holds (nn_server/served.py: ServedModel). NNOps is the service's
state (that model and the stream bookkeeping) with the ops as methods; build_service (nn_server/service.py)
makes one and registers its ops (NNOps.register). The models: SingleNetwork here (one full-image or crop
network trained from frames, a Trainer inside an OnlineTrainer) and, for the two-stage estimator,
ops_two_stage.TwoStageModel.

A model is created by `load` with `args.config` (a fresh model; `"kind": "two_stage"` for the two-stage
estimator), by `load` with `args.path` (a checkpoint of either kind), or, for a single network only,
implicitly by the first `train_frame`, which may carry `model_config`, `input`, `heatmap`, `train`, `stream`,
`keypoints_sha256` and `keypoint_names` (defaults: the default hourglass for len(uv) keypoints at 256x256
full-image input). The service holds one model at a time. Field reference: PROTOCOL.md.
"""

from __future__ import annotations

import atexit
import importlib.util
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nn_server import checkpoint as C
from nn_server import heatmaps as hm
from nn_server.nets.common import config_from_dict, config_to_dict
from nn_server.online import OnlineTrainer, StreamConfig
from nn_server.served import ServedModel, Streams, no_stream, stream_job
from nn_server.trainer import (
    InputConfig,
    Sample,
    TrainConfig,
    Trainer,
    plot_curve,
    scale_offset,
    write_history,
)
from nn_server.two_stage import ops as TS2
from nn_server.two_stage.session import DEFAULT_LEASE
from protocol import validate as V
from protocol.errors import OpError

MAX_KEYPOINTS = 1024
MC_DEFAULT_T = 20


def _bad(field: str, message: str) -> OpError:
    return OpError("bad_request", f"{field}: {message}", field)


def _dict_arg(args: dict, name: str) -> dict | None:
    v = args.get(name)
    if v is not None and not isinstance(v, dict):
        raise _bad(name, "must be an object")
    return v


def _make_trainer(cfg: dict, num_keypoints: int | None = None) -> tuple[Trainer, StreamConfig]:
    """A fresh Trainer from {"model_config", "input", "heatmap", "train", "stream", "keypoints_sha256",
    "keypoint_names"} (every part optional except that the keypoint count must be known)."""
    model = dict(cfg.get("model_config") or {"name": "hourglass"})
    if num_keypoints is not None:
        model.setdefault("num_keypoints", num_keypoints)
    try:
        mc = config_from_dict(model)
    except (ValueError, TypeError) as e:
        raise _bad("model_config", str(e)) from None
    field = "input"
    try:
        inp = InputConfig.from_dict(cfg.get("input"))
        field = "train"
        tc = TrainConfig.from_dict(cfg.get("train"))
        field = "stream"
        sc = StreamConfig(**(cfg.get("stream") or {}))
        field = "heatmap"
        spec = hm.HeatmapSpec.from_dict(cfg["heatmap"]) if cfg.get("heatmap") else None
        field = "model_config"
        t = Trainer(
            config_to_dict(mc),
            inp,
            spec,
            tc,
            str(cfg.get("keypoints_sha256") or ""),
            cfg.get("keypoint_names"),
        )
    except (ValueError, TypeError) as e:
        raise _bad(field, str(e)) from None
    return t, sc


def _uv_vis(args: dict, buffers: dict, k: int | None) -> tuple[np.ndarray, np.ndarray]:
    if "uv" in buffers:
        uv = V.get_array(buffers, "uv", ("float64", "float32"), (None, 2)).astype(np.float64)
    else:
        uv = V.get_matrix(args, "uv", (None, 2))
    if uv.shape[0] == 0 or uv.shape[0] > MAX_KEYPOINTS:
        raise _bad("uv", f"must hold 1..{MAX_KEYPOINTS} keypoints, got {uv.shape[0]}")
    if k is not None and uv.shape[0] != k:
        raise _bad("uv", f"the model has {k} keypoints, got {uv.shape[0]}")
    vis_raw = args.get("vis")
    if vis_raw is None:
        raise _bad("vis", "is required")
    if not isinstance(vis_raw, list) or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in vis_raw
    ):
        raise _bad("vis", "must be a list of integer visibility codes 0..4")
    vis = np.asarray(vis_raw, dtype=np.int64)
    if vis.shape != (uv.shape[0],):
        raise _bad("vis", f"must have {uv.shape[0]} entries (one per keypoint), got {vis.shape[0]}")
    if vis.min() < 0 or vis.max() > 4:
        raise _bad(
            "vis", "codes must lie in 0..4 (0 outside, 1 occluded, 2 self-occluded, 3 visible, 4 unknown)"
        )
    return uv, vis


def _prior(buffers: dict, k: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    pu = V.get_array(buffers, "prior_uv", ("float64", "float32"), (k, 2), finite=True, required=False)
    pv = V.get_array(buffers, "prior_valid", ("bool",), (k,), required=False)
    if pv is not None and pu is None:
        raise _bad("prior_uv", "is required when prior_valid is sent")
    return (None if pu is None else pu.astype(np.float64)), (None if pv is None else pv.copy())


def _box(args: dict) -> np.ndarray | None:
    b = V.get_matrix(args, "box", (4,), default=None)
    if b is not None and (b[2] <= b[0] or b[3] <= b[1]):
        raise _bad("box", "must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0")
    return b


def _image(buffers: dict) -> np.ndarray:
    img = V.get_image(buffers, "image")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise _bad("image", f"must be at least 8x8 pixels, got {img.shape[1]}x{img.shape[0]}")
    return np.ascontiguousarray(img)


@dataclass
class Frame:
    """A train_frame (kind "frame"), checked against the running model's keypoint count (None: no model)."""

    frame_id: str | int
    uv: np.ndarray
    vis: np.ndarray
    image: np.ndarray
    prior_uv: np.ndarray | None
    prior_valid: np.ndarray | None
    box: np.ndarray | None
    model_config: dict | None

    @classmethod
    def from_args(cls, args: dict, buffers: dict, k: int | None) -> Frame:
        frame_id = args.get("frame_id")
        if isinstance(frame_id, bool) or not isinstance(frame_id, str | int):
            raise _bad("frame_id", "is required (a string or an integer, unique per frame)")
        if "K" in args:
            V.get_K(args, "K")
        uv, vis = _uv_vis(args, buffers, k)
        image = _image(buffers)
        prior_uv, prior_valid = _prior(buffers, uv.shape[0])
        box = _box(args)
        given = _dict_arg(args, "model_config")
        for name in ("input", "heatmap", "train", "stream"):
            _dict_arg(args, name)
        return cls(frame_id, uv, vis, image, prior_uv, prior_valid, box, given)

    def sample(self) -> Sample:
        fid = f"{type(self.frame_id).__name__}:{self.frame_id}"
        return Sample(self.image.copy(), self.uv, self.vis, self.prior_uv, self.prior_valid, self.box, fid)


def _target_uv(t: Trainer, s: Sample) -> list:
    """Where this frame's (un-augmented) heatmap target peaks, decoded and mapped back to image px."""
    p = t.prepare(s, train=False)
    if t.model.loss_kind == "coord_mse":
        uv_in = p.uv
    else:
        size = t.heatmap.heatmap_size(*t.input_hw)
        maps = hm.render_gaussians(p.uv, p.valid, size, t.heatmap.stride, t.heatmap.sigma_px)
        uv_in, _ = hm.decode(maps, t.heatmap.stride, t.heatmap.decoder)
    from nn_server.augment import apply_affine, invert

    uv = apply_affine(invert(p.A), uv_in)
    return [uv[j].tolist() if p.valid[j] else None for j in range(len(uv))]


def _model_info(t: Trainer) -> dict:
    return {
        "name": t.model_cfg.name,
        "config": config_to_dict(t.model_cfg),
        "num_keypoints": t.model.num_keypoints,
        "keypoint_names": list(t.keypoint_names),
        "uses_priors": bool(t.model.uses_priors),
        "step": t.step_count,
        "input": t.input_cfg.to_dict(),
        "heatmap": t.heatmap.to_dict(),
        "keypoints_sha256": t.keypoints_sha256,
        "device": str(t.device),
        "bf16": bool(t.bf16),
        "channels_last": bool(t.channels_last),
        "pretrained": bool(getattr(t.model_cfg, "pretrained", False)),
    }


def _uncertainty_available() -> bool:
    return importlib.util.find_spec("nn_server.uncertainty.predict") is not None


# ----- the single-network model -----------------------------------------------------------------------------


class SingleNetwork(ServedModel):
    """One keypoint network (the thesis's hourglass etc.), trained online from frames (train_frame)."""

    kind = "single"

    def __init__(self, online: OnlineTrainer, streams: Streams) -> None:
        super().__init__(streams)
        self.online = online

    @property
    def trainer(self) -> Trainer:
        return self.online.trainer

    @classmethod
    def for_first_frame(cls, args: dict, frame: Frame, streams: Streams) -> SingleNetwork:
        """The model the first train_frame creates when the service holds none (module doc)."""
        t, sc = _make_trainer(args, frame.uv.shape[0])
        return cls(OnlineTrainer(t, sc), streams)

    def start(self) -> None:
        self.online.start()

    def close(self, timeout: float = 30.0) -> None:
        self.online.stop(timeout=timeout)

    def info(self) -> dict:
        return _model_info(self.trainer)

    def uses_priors(self) -> bool:
        return bool(self.trainer.model.uses_priors)

    # ----- training

    def train_frame(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        if V.get_str(args, "kind", "frame", choices=("frame", "view")) == "view":
            raise no_stream()  # views train a two-stage model
        frame = Frame.from_args(args, buffers, self.trainer.model.num_keypoints)
        if frame.model_config is not None:
            self._check_model_config(frame.model_config)
        return self.submit(args, frame)

    def _check_model_config(self, given: dict) -> None:
        running = config_to_dict(self.trainer.model_cfg)
        try:
            want = config_to_dict(
                config_from_dict({"num_keypoints": self.trainer.model.num_keypoints, **given})
            )
        except (ValueError, TypeError) as e:
            raise _bad("model_config", str(e)) from None
        if want != running:
            raise _bad("model_config", f"differs from the running model {running}; use load to replace it")

    def submit(self, args: dict, frame: Frame) -> tuple[dict, dict]:
        """Queue a checked frame for the training thread; the train_frame reply."""
        online = self.online
        sha = args.get("keypoints_sha256")
        if sha and online.trainer.keypoints_sha256 and sha != online.trainer.keypoints_sha256:
            raise _bad("keypoints_sha256", "does not match the running model's keypoint set")
        sample = frame.sample()
        res = online.submit(sample)
        if res.get("accepted") and not res.get("duplicate"):
            self.streams.frame_arrived(args)
        elif not res.get("accepted"):
            self.streams.frame_refused(args)
        res.update({"frame_id": frame.frame_id, "step": online.trainer.step_count, "ring": len(online.ring)})
        if V.get_bool(args, "echo_target", False):
            res["target_uv"] = _target_uv(online.trainer, sample)
        return res, {}

    def train_start(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        """train_start with source "stream": scene services send full frames (kind "frame")."""
        if V.get_str(args, "source", choices=("pool", "stream")) != "stream":
            raise _bad(
                "source",
                "a single network trains from frames: source 'stream' (pools train two-stage models)",
            )
        job, frames = stream_job(args, self.trainer.keypoints_sha256, always_check=False)
        timeout = V.get_float(args, "lease_timeout_s", 10.0, lo=0.5, hi=3600.0)
        table = self.streams.open({**job, "kind": "frame"}, frames, timeout)
        return {"started": True, "status": {"stream": table.status()}}, {}

    def train_status(self, args: dict) -> dict:
        st = self.online.status()
        st["model"] = _model_info(self.trainer)
        stream = self.streams.status()
        if stream is not None:
            st["stream"] = stream
        return st

    # ----- checkpoints

    def save(self, path: Path, args: dict) -> dict:
        online = self.online
        # the step is the one inside the file: training goes on while it is written, so the counter read
        # afterwards can be ahead of the checkpoint
        ckpt = online.trainer.checkpoint()
        try:
            written = C.save_checkpoint(path, ckpt)
        except OSError as e:
            raise _bad("path", f"cannot write {path}: {e}") from None
        res = {"path": str(written), "step": int(ckpt["step"]), "bytes": written.stat().st_size}
        if V.get_bool(args, "curve", False) and online.history:
            csv_path = write_history(path.with_suffix(".csv"), online.history)
            res["csv"] = str(csv_path)
            res["curve_png"] = str(plot_curve(csv_path, path.with_suffix(".png")))
        return res

    # ----- predict

    def predict(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        t_start = time.perf_counter()
        tr = self.trainer
        k = tr.model.num_keypoints
        image = _image(buffers)
        prior_uv, prior_valid = _prior(buffers, k)
        box = _box(args)
        if V.get_int(args, "max_instances", 0, lo=0) > 1:
            raise _bad(
                "max_instances", "a single network predicts one instance: a two-stage model finds several"
            )
        sha = V.get_str(args, "keypoints_sha256", "")
        if sha and tr.keypoints_sha256 and sha != tr.keypoints_sha256:
            raise _bad("keypoints_sha256", f"the model was trained for keypoint set {tr.keypoints_sha256}")
        want_heat = V.get_bool(args, "return_heatmaps", False)
        want_samples = V.get_bool(args, "return_samples", False)
        bf16 = V.get_bool(args, "bf16", False)
        heat_model = tr.model.loss_kind != "coord_mse"
        use_part2 = heat_model and _uncertainty_available()
        # MC dropout with 20 passes by default (PK-ROKED); the regression baseline has no heatmaps: one pass
        t = V.get_int(args, "t", MC_DEFAULT_T if use_part2 else 1, lo=1, hi=256)
        if t > 1 and not use_part2:
            raise _bad("t", "MC dropout (t > 1) needs a heatmap model and nn_server.uncertainty")
        with tr.lock:
            s = Sample(image, np.zeros((k, 2)), np.zeros(k, int), prior_uv, prior_valid, box)
            prep = tr.prepare(s, train=False)
            scale, offset = scale_offset(prep.A)
            if use_part2:
                x = tr.input_tensor([prep])
                res, out_bufs = self._predict_mc(args, x, t, (scale, offset), bf16, want_samples, want_heat)
            else:
                r = tr.predict_arrays(image, prior_uv, prior_valid, box, bf16=bf16)
                res, out_bufs = _one_pass_reply(tr, r, heat_model, want_heat)
        timing = dict(res.get("timing_ms", {}))
        timing["total"] = 1e3 * (time.perf_counter() - t_start)
        res["timing_ms"] = timing
        res["input_transform"] = {"scale": list(scale), "offset": list(offset), "input_hw": list(tr.input_hw)}
        res["model"] = {
            "name": tr.model_cfg.name,
            "step": tr.step_count,
            "keypoints_sha256": tr.keypoints_sha256,
            "uses_priors": bool(tr.model.uses_priors),
            "prior_used": prior_uv is not None,
        }
        return res, out_bufs

    def _predict_mc(
        self, args: dict, x, t: int, transform: tuple, bf16: bool, want_samples: bool, want_heat: bool
    ) -> tuple[dict, dict]:
        """MC-dropout keypoints and covariances (nn_server.uncertainty.predict) for the input tensor x."""
        from nn_server.uncertainty.predict import predict_keypoints

        tr = self.trainer
        scale, offset = transform
        method = V.get_str(
            args, "method", "moments", choices=("moments", "moments_paper", "explicit", "heteroscedastic")
        )
        seed = V.get_int(args, "seed", 0, lo=0)
        try:
            res = predict_keypoints(
                tr.model,
                x,
                tr.heatmap,
                t=t,
                method=method,
                calibration=tr.calibration or None,
                generator_seed=seed,
                return_samples=want_samples,
                return_belief=want_heat,
                names=tr.keypoint_names,
                crop_scale=scale,
                crop_offset=offset,
                bf16=bf16,
            )
        except ValueError as e:
            raise _bad("method", str(e)) from None
        out_bufs: dict = {}
        if "belief" in res:
            out_bufs["heatmaps"] = np.ascontiguousarray(res.pop("belief"), dtype=np.float32)
        if "samples" in res:
            out_bufs["samples"] = np.ascontiguousarray(res.pop("samples"), dtype=np.float64)
        return res, out_bufs


def _one_pass_reply(tr: Trainer, r: dict, heat_model: bool, want_heat: bool) -> tuple[dict, dict]:
    """predict's keypoints from one deterministic pass (Trainer.predict_arrays): quantisation covariances."""
    res = {
        "keypoints": [
            {
                "name": tr.keypoint_names[j],
                "uv": r["uv"][j].tolist(),
                "cov": r["cov"][j].tolist(),
                "score": float(r["score"][j]),
                "visible_pred": bool(r["score"][j] >= 0.3) if heat_model else True,
            }
            for j in range(tr.model.num_keypoints)
        ],
        "covariance": {"method": "quantisation", "calibrated": False, "t": 1, "units": "px^2, image frame"},
    }
    out_bufs = {}
    if want_heat and r["heatmaps"] is not None:
        out_bufs["heatmaps"] = np.ascontiguousarray(r["heatmaps"], dtype=np.float32)
    return res, out_bufs


# ----- building a model (load) ------------------------------------------------------------------------------


def model_from_config(
    cfg: dict, stream: dict | None, streams: Streams, buffers: dict | None = None
) -> ServedModel:
    """load with `config`: a fresh two-stage model (kind "two_stage"; its hull may come as the buffer "hull_m")
    or a fresh single network."""
    if cfg.get("kind") == "two_stage":
        return TS2.TwoStageModel.from_config(cfg, streams, buffers or {})
    if "num_keypoints" not in (cfg.get("model_config") or {}):
        raise _bad("config", "config.model_config.num_keypoints is required")
    t, sc = _make_trainer({**cfg, "stream": stream or cfg.get("stream")})
    return SingleNetwork(OnlineTrainer(t, sc), streams)


def model_from_checkpoint(path: str, args: dict, stream: dict | None, streams: Streams) -> ServedModel:
    """load with `path`: the checkpoint's model, a two-stage model or a single network."""
    from nn_server.two_stage.model import TwoStage, is_two_stage

    try:
        ck = C.load_checkpoint(path)
    except C.CheckpointError as e:
        raise _bad("path", str(e)) from None
    if is_two_stage(ck):
        try:
            return TS2.TwoStageModel(TwoStage.from_checkpoint(ck), streams)
        except (ValueError, TypeError, KeyError, RuntimeError, C.CheckpointError) as e:
            raise _bad("path", f"{path}: checkpoint does not build a two-stage model: {e}") from None
    try:
        t = Trainer.from_checkpoint(ck, _dict_arg(args, "train"))
    except C.CheckpointError as e:
        raise _bad("path", str(e)) from None
    except (ValueError, TypeError, KeyError, RuntimeError) as e:
        raise _bad("path", f"{path}: checkpoint does not build a model: {e}") from None
    try:
        sc = StreamConfig(**(stream or {}))
    except (ValueError, TypeError) as e:
        raise _bad("stream", str(e)) from None
    return SingleNetwork(OnlineTrainer(t, sc), streams)


# ----- the service's state and ops --------------------------------------------------------------------------


class NNOps:
    """The NN service's state, its one served model (None until load or the first train_frame) and the stream
    bookkeeping, with the ops as methods. The ops call the model's interface (ServedModel)."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.model: ServedModel | None = None
        self.streams = Streams()

    def require(self) -> ServedModel:
        model = self.model
        if model is None:
            raise OpError(
                "not_ready", "no model yet: send train_frame, or load a checkpoint or a config", "model"
            )
        return model

    def install(self, model: ServedModel) -> None:
        """The service holds one model: a new one replaces (and stops) the old, and closes its stream."""
        with self.lock:
            old, self.model = self.model, model
        if old is not None:
            old.close()
        self.streams.close()
        model.start()

    def close(self, timeout: float = 20.0) -> None:
        """At exit: let the training thread finish its step before the interpreter tears torch down under it
        (a daemon thread killed inside a torch op aborts the process with "terminate called without an active
        exception")."""
        with self.lock:
            model = self.model
        if model is not None:
            model.close(timeout=timeout)
        self.streams.close()

    # ----- ops

    def handle_train_frame(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        kind = V.get_str(args, "kind", "frame", choices=("frame", "view"))
        first: tuple[SingleNetwork, Frame] | None = None
        with self.lock:
            model = self.model
            if model is None and kind == "frame":
                frame = Frame.from_args(args, buffers, None)
                single = SingleNetwork.for_first_frame(args, frame, self.streams)
                self.install(single)
                first = single, frame
        if first is not None:
            return first[0].submit(args, first[1])
        if model is None:
            raise no_stream()  # views train a two-stage model
        return model.train_frame(args, buffers)

    def handle_train_status(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        model = self.model
        if model is None:
            return {"model": None, "training": False, "step": 0}, {}
        return model.train_status(args), {}

    def handle_train_start(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        return self.require().train_start(args, buffers)

    def handle_train_stop(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        model = self.model
        if model is None:
            self.streams.close()
            return {"stopped": self.streams.table is not None, "status": None}, {}
        return model.train_stop(), {}

    def handle_lease(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        worker = V.get_str(args, "worker")
        n = V.get_int(args, "n", DEFAULT_LEASE, lo=1, hi=256)
        info = args.get("info") if isinstance(args.get("info"), dict) else None
        table = self.streams.table
        if table is None:
            return {"state": "none", "indices": [], "retry_after_ms": 1000}, {}
        model = self.model
        if model is not None and model.finished():
            table.close()
        res = table.lease(worker, n, info)
        if res["state"] == "open":
            res["job"] = table.job
        return res, {}

    def handle_predict(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        return self.require().predict(args, buffers)

    def handle_save(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        path = Path(V.get_str(args, "path"))
        if path.suffix == ".tmp":
            raise _bad("path", "must not end in .tmp (used for the atomic write)")
        return self.require().save(path, args), {}

    def handle_load(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        cfg = _dict_arg(args, "config")
        if (cfg is None) == (args.get("path") is None):
            raise _bad("path", "give exactly one of path (a checkpoint) or config (a fresh model)")
        stream = _dict_arg(args, "stream")
        if cfg is not None:
            model, source = model_from_config(cfg, stream, self.streams, buffers), "config"
        else:
            path = V.get_str(args, "path")
            model, source = model_from_checkpoint(path, args, stream, self.streams), str(path)
        self.install(model)
        return {"loaded": True, "source": source, "model": model.info()}, model.info_buffers()

    def info_extra(self) -> dict:
        model = self.model
        if model is None:
            return {"model": None, "uses_priors": None}
        return {"model": model.info(), "uses_priors": model.uses_priors()}

    def register(self, svc) -> None:
        atexit.register(self.close)
        svc.register("train_frame", self.handle_train_frame, idempotent=True, long=False)
        svc.register("train_status", self.handle_train_status, idempotent=True, long=False)
        svc.register("predict", self.handle_predict, idempotent=True, long=True)
        svc.register("save", self.handle_save, idempotent=True, long=True)
        svc.register("load", self.handle_load, idempotent=True, long=True)
        svc.register("train_start", self.handle_train_start, idempotent=True, long=True)
        svc.register("train_stop", self.handle_train_stop, idempotent=True, long=False)
        svc.register("lease", self.handle_lease, idempotent=False, long=False)
        svc.info_extra = self.info_extra
