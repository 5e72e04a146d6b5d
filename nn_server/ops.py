"""The NN service's ops (train_frame, train_status, predict, save, load, train_start, train_stop, lease): thin
adapters over Trainer/OnlineTrainer (one full-image or crop network trained from frames) and, for the two-stage
estimator, nn_server/ops_two_stage.py.

A model is created by `load` with `args.config` (a fresh model; `"kind": "two_stage"` for the two-stage
estimator), by `load` with `args.path` (a checkpoint of either kind), or, for a single network only, implicitly
by the first `train_frame`, which may carry `model_config`, `input`, `heatmap`, `train`, `stream`,
`keypoints_sha256` and `keypoint_names` (defaults: the default hourglass for len(uv) keypoints at 256x256
full-image input). The service holds one model at a time. Field reference: PROTOCOL.md.
"""

from __future__ import annotations

import atexit
import importlib.util
import threading
import time
from pathlib import Path

import numpy as np

from protocol import validate as V
from protocol.errors import OpError

from . import checkpoint as C
from . import heatmaps as hm
from . import ops_two_stage as TS2
from .nets.common import config_from_dict, config_to_dict
from .online import OnlineTrainer, StreamConfig
from .trainer import InputConfig, Sample, TrainConfig, Trainer, plot_curve, scale_offset, write_history

MAX_KEYPOINTS = 1024


class NNState:
    """The service's one model (inside an OnlineTrainer, so that train_frame can feed it)."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.online: OnlineTrainer | None = None

    def require(self) -> OnlineTrainer:
        if self.online is None:
            raise OpError(
                "not_ready", "no model yet: send train_frame, or load a checkpoint or a config", "model"
            )
        return self.online

    def replace(self, online: OnlineTrainer) -> None:
        with self.lock:
            old, self.online = self.online, online
        if old is not None:
            old.stop()
        online.start()


STATE = NNState()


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


def _keypoint_count(online: OnlineTrainer | None) -> int | None:
    return online.trainer.model.num_keypoints if online is not None else None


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


# ----- ops ---------------------------------------------------------------------------------------------------


def handle_train_frame(args: dict, buffers: dict) -> tuple[dict, dict]:
    kind = V.get_str(args, "kind", "frame", choices=("frame", "view"))
    if kind == "view" or TS2.TS.model is not None:
        if kind != "view":
            raise _bad(
                "kind", "the two-stage model trains from views (kind 'view') or from a pool (train_start)"
            )
        return TS2.handle_train_view(args, buffers)
    frame_id = args.get("frame_id")
    if isinstance(frame_id, bool) or not isinstance(frame_id, str | int):
        raise _bad("frame_id", "is required (a string or an integer, unique per frame)")
    if "K" in args:
        V.get_K(args, "K")
    with STATE.lock:
        online = STATE.online
        k = _keypoint_count(online)
        uv, vis = _uv_vis(args, buffers, k)
        image = _image(buffers)
        prior_uv, prior_valid = _prior(buffers, uv.shape[0])
        box = _box(args)
        given = _dict_arg(args, "model_config")
        for name in ("input", "heatmap", "train", "stream"):
            _dict_arg(args, name)
        if online is None:
            t, sc = _make_trainer(args, uv.shape[0])
            online = OnlineTrainer(t, sc)
            STATE.replace(online)
        elif given is not None:
            running = config_to_dict(online.trainer.model_cfg)
            try:
                want = config_to_dict(config_from_dict({"num_keypoints": k, **given}))
            except (ValueError, TypeError) as e:
                raise _bad("model_config", str(e)) from None
            if want != running:
                raise _bad(
                    "model_config", f"differs from the running model {running}; use load to replace it"
                )
    sha = args.get("keypoints_sha256")
    if sha and online.trainer.keypoints_sha256 and sha != online.trainer.keypoints_sha256:
        raise _bad("keypoints_sha256", "does not match the running model's keypoint set")
    sample = Sample(
        image.copy(), uv, vis, prior_uv, prior_valid, box, f"{type(frame_id).__name__}:{frame_id}"
    )
    res = online.submit(sample)
    if res.get("accepted") and not res.get("duplicate"):
        TS2.frame_arrived(args)
    elif not res.get("accepted"):
        TS2.frame_refused(args)
    res.update({"frame_id": frame_id, "step": online.trainer.step_count, "ring": len(online.ring)})
    if V.get_bool(args, "echo_target", False):
        res["target_uv"] = _target_uv(online.trainer, sample)
    return res, {}


def _target_uv(t: Trainer, s: Sample) -> list:
    """Where this frame's (un-augmented) heatmap target peaks, decoded and mapped back to image px."""
    p = t.prepare(s, train=False)
    if t.model.loss_kind == "coord_mse":
        uv_in = p.uv
    else:
        size = t.heatmap.heatmap_size(*t.input_hw)
        maps = hm.render_gaussians(p.uv, p.valid, size, t.heatmap.stride, t.heatmap.sigma_px)
        uv_in, _ = hm.decode(maps, t.heatmap.stride, t.heatmap.decoder)
    from .augment import apply_affine, invert

    uv = apply_affine(invert(p.A), uv_in)
    return [uv[j].tolist() if p.valid[j] else None for j in range(len(uv))]


def handle_train_status(args: dict, buffers: dict) -> tuple[dict, dict]:
    if TS2.TS.model is not None:
        st = TS2.status_fields()
        if st is None:
            return {
                "model": TS2.model_info(TS2.TS.model),
                "training": False,
                "step": TS2.TS.model.kp.step_count,
            }, {}
        return st, {}
    online = STATE.online
    if online is None:
        return {"model": None, "training": False, "step": 0}, {}
    st = online.status()
    st["model"] = _model_info(online.trainer)
    stream = TS2.stream_status()
    if stream is not None:
        st["stream"] = stream
    return st, {}


def handle_train_start(args: dict, buffers: dict) -> tuple[dict, dict]:
    if TS2.TS.model is not None:
        return TS2.handle_train_start(args, buffers)
    online = STATE.require()
    if V.get_str(args, "source", choices=("pool", "stream")) != "stream":
        raise _bad(
            "source", "a single network trains from frames: source 'stream' (pools train two-stage models)"
        )
    return TS2.open_frame_stream(args, online.trainer.keypoints_sha256)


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


MC_DEFAULT_T = 20


def handle_predict(args: dict, buffers: dict) -> tuple[dict, dict]:
    if TS2.TS.model is not None:
        return TS2.handle_predict(args, buffers)
    t_start = time.perf_counter()
    online = STATE.require()
    tr = online.trainer
    k = tr.model.num_keypoints
    image = _image(buffers)
    prior_uv, prior_valid = _prior(buffers, k)
    box = _box(args)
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
    out_bufs: dict = {}
    with tr.lock:
        s = Sample(image, np.zeros((k, 2)), np.zeros(k, int), prior_uv, prior_valid, box)
        prep = tr.prepare(s, train=False)
        x = tr.input_tensor([prep])
        scale, offset = scale_offset(prep.A)
        if use_part2:
            from nn_server.uncertainty.predict import predict_keypoints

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
            if "belief" in res:
                out_bufs["heatmaps"] = np.ascontiguousarray(res.pop("belief"), dtype=np.float32)
            if "samples" in res:
                out_bufs["samples"] = np.ascontiguousarray(res.pop("samples"), dtype=np.float64)
        else:
            r = tr.predict_arrays(image, prior_uv, prior_valid, box, bf16=bf16)
            res = {
                "keypoints": [
                    {
                        "name": tr.keypoint_names[j],
                        "uv": r["uv"][j].tolist(),
                        "cov": r["cov"][j].tolist(),
                        "score": float(r["score"][j]),
                        "visible_pred": bool(r["score"][j] >= 0.3) if heat_model else True,
                    }
                    for j in range(k)
                ],
                "covariance": {
                    "method": "quantisation",
                    "calibrated": False,
                    "t": 1,
                    "units": "px^2, image frame",
                },
            }
            if want_heat and r["heatmaps"] is not None:
                out_bufs["heatmaps"] = np.ascontiguousarray(r["heatmaps"], dtype=np.float32)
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


def handle_save(args: dict, buffers: dict) -> tuple[dict, dict]:
    path = Path(V.get_str(args, "path"))
    if path.suffix == ".tmp":
        raise _bad("path", "must not end in .tmp (used for the atomic write)")
    if TS2.TS.model is not None:
        m = TS2.TS.model
        try:
            written = TS2.TS.session.save(path) if TS2.TS.session is not None else m.save(path)
        except OSError as e:
            raise _bad("path", f"cannot write {path}: {e}") from None
        return {"path": str(written), "step": m.kp.step_count, "bytes": written.stat().st_size}, {}
    online = STATE.require()
    try:
        written = online.trainer.save(path)
    except OSError as e:
        raise _bad("path", f"cannot write {path}: {e}") from None
    res = {"path": str(written), "step": online.trainer.step_count, "bytes": written.stat().st_size}
    if V.get_bool(args, "curve", False) and online.history:
        csv_path = write_history(path.with_suffix(".csv"), online.history)
        res["csv"] = str(csv_path)
        res["curve_png"] = str(plot_curve(csv_path, path.with_suffix(".png")))
    return res, {}


def handle_load(args: dict, buffers: dict) -> tuple[dict, dict]:
    cfg = _dict_arg(args, "config")
    path = args.get("path")
    if (cfg is None) == (path is None):
        raise _bad("path", "give exactly one of path (a checkpoint) or config (a fresh model)")
    stream = _dict_arg(args, "stream")
    if cfg is not None and cfg.get("kind") == "two_stage":
        model = TS2.model_from_config(cfg)
        _replace_with_two_stage(model)
        return {"loaded": True, "source": "config", "model": TS2.model_info(model)}, {}
    if cfg is None:
        path = V.get_str(args, "path")
        try:
            ck = C.load_checkpoint(path)
        except C.CheckpointError as e:
            raise _bad("path", str(e)) from None
        from .two_stage import TwoStage, is_two_stage

        if is_two_stage(ck):
            try:
                model = TwoStage.from_checkpoint(ck)
            except (ValueError, TypeError, KeyError, RuntimeError, C.CheckpointError) as e:
                raise _bad("path", f"{path}: checkpoint does not build a two-stage model: {e}") from None
            _replace_with_two_stage(model)
            return {"loaded": True, "source": str(path), "model": TS2.model_info(model)}, {}
    if cfg is not None:
        if "num_keypoints" not in (cfg.get("model_config") or {}):
            raise _bad("config", "config.model_config.num_keypoints is required")
        t, sc = _make_trainer({**cfg, "stream": stream or cfg.get("stream")})
    else:
        path = V.get_str(args, "path")
        try:
            ck = C.load_checkpoint(path)
            t = Trainer.from_checkpoint(ck, _dict_arg(args, "train"))
        except C.CheckpointError as e:
            raise _bad("path", str(e)) from None
        except (ValueError, TypeError, KeyError, RuntimeError) as e:
            raise _bad("path", f"{path}: checkpoint does not build a model: {e}") from None
        try:
            sc = StreamConfig(**(stream or {}))
        except (ValueError, TypeError) as e:
            raise _bad("stream", str(e)) from None
    TS2.TS.set_model(None)
    STATE.replace(OnlineTrainer(t, sc))
    return {"loaded": True, "source": "config" if cfg is not None else str(path), "model": _model_info(t)}, {}


def _replace_with_two_stage(model) -> None:
    """The service holds one model: a two-stage model replaces (and stops) a single network and vice versa."""
    with STATE.lock:
        old, STATE.online = STATE.online, None
    if old is not None:
        old.stop()
    TS2.TS.set_model(model)


def info_extra() -> dict:
    if TS2.TS.model is not None:
        return {"model": TS2.model_info(TS2.TS.model), "uses_priors": TS2.TS.model.kp.model.uses_priors}
    online = STATE.online
    if online is None:
        return {"model": None, "uses_priors": None}
    t = online.trainer
    return {"model": _model_info(t), "uses_priors": bool(t.model.uses_priors)}


def _shutdown() -> None:
    # Let the training thread finish its step before the interpreter tears torch down under it (a daemon
    # thread killed inside a torch op aborts the process with "terminate called without an active exception").
    online = STATE.online
    if online is not None:
        online.stop(timeout=20.0)
    TS2.TS.set_model(None)


def register(svc) -> None:
    atexit.register(_shutdown)
    svc.register("train_frame", handle_train_frame, idempotent=True, long=False)
    svc.register("train_status", handle_train_status, idempotent=True, long=False)
    svc.register("predict", handle_predict, idempotent=True, long=True)
    svc.register("save", handle_save, idempotent=True, long=True)
    svc.register("load", handle_load, idempotent=True, long=True)
    svc.register("train_start", handle_train_start, idempotent=True, long=True)
    svc.register("train_stop", TS2.handle_train_stop, idempotent=True, long=False)
    svc.register("lease", TS2.handle_lease, idempotent=False, long=False)
