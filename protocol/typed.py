"""Typed clients: one method per op of the op table (protocol/ops.py), keyword arguments named like the wire args
of PROTOCOL.md (sections 8-10).

`SceneClient` (scene_server ops) and `NNClient` (nn_server ops) are protocol.client.Client subclasses, so they keep
its Lazy-Pirate retries, per-op deadlines, `call`, `close`, `wait_ready` and context manager. Each op method
builds the args dict and the buffers and calls `Client.call`:

- a wire arg left at None is not sent (the service applies its default), as the hand-built calls did; the one
  arg where null and absent differ (`render_pool`'s `symmetries`) defaults to `OMIT` instead;
- an arg that PROTOCOL.md allows either in `args` or as a buffer (`raycast`'s `uv`, `project`'s `points`,
  `score`'s poses) travels as a buffer when given as a numpy array and in `args` otherwise;
- every method takes the keyword-only call options `timeout_s`, `retries` and `wait_busy_s` of `Client.call`
  (the op table's deadline and the client's retries when left out);
- a method returns the result dict, or `(result, buffers)` for the ops whose reply can carry buffers (`echo`,
  `render`, `raycast`, `project`, `render_pool`, `predict`);
- errors are Client.call's: RemoteError for `ok: false`, ServiceTimeout when no reply comes.

The args are inserted in a fixed order per op (the order the callers built them in), so a typed call sends the
same header bytes as the hand-built dict it replaced wherever that dict had this order.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, Self

import numpy as np

from .client import Client

__all__ = ["NNClient", "OMIT", "SceneClient"]

Result = dict[str, Any]
Buffers = dict[str, np.ndarray]


class _Omit:
    def __repr__(self) -> str:
        return "OMIT"


OMIT: Any = _Omit()  # "do not send this arg" where None means null on the wire


def _args(**kw: Any) -> dict:
    """The args dict in the order given, without the args left at None (or OMIT)."""
    return {k: v for k, v in kw.items() if v is not None and v is not OMIT}


def _fspath(p: str | os.PathLike | None) -> str | None:
    return None if p is None else os.fspath(p)


def _split(name: str, value: Any, args: dict, buffers: dict) -> None:
    """An arg that may travel in args (nested lists) or as a buffer (numpy array)."""
    if value is None:
        return
    if isinstance(value, np.ndarray):
        buffers[name] = value
    else:
        args[name] = value


class _Common(Client):
    """The ops both services answer."""

    def __enter__(self) -> Self:
        return self

    def _op(
        self,
        op: str,
        args: dict | None = None,
        buffers: dict | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> tuple[Result, Buffers]:
        return self.call(
            op, args or {}, buffers or None, timeout_s=timeout_s, retries=retries, wait_busy_s=wait_busy_s
        )

    def ping(
        self, timeout_s: float | None = 1.0, *, retries: int | None = None, wait_busy_s: float = 0.0
    ) -> Result:
        """`{"pong": true, "service", "time"}`. (Client.ping's signature: a 1 s deadline unless given.)"""
        return self._op("ping", None, None, timeout_s, retries, wait_busy_s)[0]

    def info(
        self, *, timeout_s: float | None = None, retries: int | None = None, wait_busy_s: float = 0.0
    ) -> Result:
        """The service's name, version, ops, limits, busy op (and its own keys: `meshes`, `model`)."""
        return self._op("info", None, None, timeout_s, retries, wait_busy_s)[0]

    def echo(
        self,
        buffers: Mapping[str, Any] | None = None,
        *,
        hash: bool | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
        **args: Any,
    ) -> tuple[Result, Buffers]:
        """The buffers back unchanged, `result.sha256` per buffer (`hash=False` skips it), `result.args` = args."""
        a = ({} if hash is None else {"hash": hash}) | args  # echoed args go as given, None included
        return self._op("echo", a, dict(buffers or {}), timeout_s, retries, wait_busy_s)


class SceneClient(_Common):
    """A client of scene_server: Generate, Convert and Control ops (PROTOCOL.md section 9)."""

    def load_mesh(
        self,
        *,
        path: str | os.PathLike,
        units: str | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> Result:
        """Load a mesh file on the service's machine; the result has `mesh_id`, `diameter`, `bounds`, ..."""
        a = _args(path=_fspath(path), units=units)
        return self._op("load_mesh", a, None, timeout_s, retries, wait_busy_s)[0]

    def render(
        self,
        *,
        K: Any,
        width: int,
        height: int,
        mesh_id: str | None = None,
        R: Any = None,
        t: Any = None,
        objects: Sequence[Mapping[str, Any]] | None = None,
        options: Mapping[str, Any] | None = None,
        background: np.ndarray | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> tuple[Result, Buffers]:
        """Render one object (mesh_id, R, t) or several (`objects`); buffers rgb, depth, mask (instance, face_id)."""
        a = _args(
            mesh_id=mesh_id, K=K, R=R, t=t, objects=objects, width=width, height=height, options=options
        )
        b = {} if background is None else {"background": background}
        return self._op("render", a, b, timeout_s, retries, wait_busy_s)

    def raycast(
        self,
        *,
        mesh_id: str,
        K: Any,
        R: Any,
        t: Any,
        uv: Any,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> tuple[Result, Buffers]:
        """Pixels -> first hit in the model frame. uv: [u, v], [[u, v], ...] (args) or an [N, 2] array (buffer)."""
        a = _args(mesh_id=mesh_id, K=K, R=R, t=t)
        b: dict = {}
        _split("uv", uv, a, b)
        return self._op("raycast", a, b, timeout_s, retries, wait_busy_s)

    def project(
        self,
        *,
        K: Any,
        R: Any,
        t: Any,
        width: int,
        height: int,
        points: Any,
        mesh_id: str | None = None,
        others: Sequence[Mapping[str, Any]] | None = None,
        tol_m: float | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> tuple[Result, Buffers]:
        """Model-frame points -> uv, z, vis. points: N x 3 lists (args) or an [N, 3] array (buffer form)."""
        a = _args(mesh_id=mesh_id, K=K, R=R, t=t, width=width, height=height)
        b: dict = {}
        _split("points", points, a, b)
        a.update(_args(others=others, tol_m=tol_m))
        return self._op("project", a, b, timeout_s, retries, wait_busy_s)

    def seed(
        self,
        *,
        mesh_id: str,
        method: str,
        n: int,
        seed: int | None = None,
        views: int | None = None,
        min_spacing_m: float | None = None,
        out: str | os.PathLike | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> Result:
        """Propose n keypoints; the result has `keypoints` (the keyloc.keypoints file), `warnings`, `spread`."""
        a = _args(
            mesh_id=mesh_id,
            method=method,
            n=n,
            seed=seed,
            views=views,
            min_spacing_m=min_spacing_m,
            out=_fspath(out),
        )
        return self._op("seed", a, None, timeout_s, retries, wait_busy_s)[0]

    def solve_pnp(
        self,
        *,
        K: Any,
        xyz: np.ndarray,
        uv: np.ndarray,
        cov: np.ndarray | None = None,
        dist: Sequence[float] | None = None,
        method: str | None = None,
        ransac: bool | None = None,
        ransac_px: float | None = None,
        refine: str | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> Result:
        """The pose of keypoints xyz [N, 3] from their detections uv [N, 2] (and covariances cov [N, 2, 2])."""
        a = _args(method=method, ransac=ransac, ransac_px=ransac_px, refine=refine, K=K, dist=dist)
        b = {"xyz": xyz, "uv": uv}
        if cov is not None:
            b["cov"] = cov
        return self._op("solve_pnp", a, b, timeout_s, retries, wait_busy_s)[0]

    def score(
        self,
        *,
        R_est: Any,
        t_est: Any,
        R_gt: Any,
        t_gt: Any,
        metrics: Sequence[str] | None = None,
        K: Any = None,
        mesh_id: str | None = None,
        diameter_m: float | None = None,
        model_info: Mapping[str, Any] | None = None,
        max_sym_disc_step: float | None = None,
        model_info_unit_to_m: float | None = None,
        symmetries: Sequence[Mapping[str, Any]] | None = None,
        symmetric: bool | None = None,
        correct_k: float | None = None,
        vsd_delta_m: float | None = None,
        vsd_taus: Sequence[float] | None = None,
        model_points: np.ndarray | None = None,
        model_faces: np.ndarray | None = None,
        kp3d: np.ndarray | None = None,
        uv_gt: np.ndarray | None = None,
        kp_mask: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> Result:
        """Per-estimate pose errors. The poses: arrays (buffers) or nested lists (args); the rest are buffers."""
        a = _args(
            metrics=metrics,
            K=K,
            mesh_id=mesh_id,
            diameter_m=diameter_m,
            model_info=model_info,
            max_sym_disc_step=max_sym_disc_step,
            model_info_unit_to_m=model_info_unit_to_m,
            symmetries=symmetries,
            symmetric=symmetric,
            correct_k=correct_k,
            vsd_delta_m=vsd_delta_m,
            vsd_taus=vsd_taus,
        )
        b: dict = {}
        for name, value in (("R_est", R_est), ("t_est", t_est), ("R_gt", R_gt), ("t_gt", t_gt)):
            _split(name, value, a, b)
        extra = {
            "model_points": model_points,
            "model_faces": model_faces,
            "kp3d": kp3d,
            "uv_gt": uv_gt,
            "kp_mask": kp_mask,
            "depth": depth,
        }
        b.update({k: v for k, v in extra.items() if v is not None})
        return self._op("score", a, b, timeout_s, retries, wait_busy_s)[0]

    def render_pool(
        self,
        *,
        mesh_id: str,
        keypoints: Mapping[str, Any],
        config: Mapping[str, Any] | None = None,
        seed: int | None = None,
        out: str | os.PathLike | None = None,
        n_views: int | None = None,
        shards: Sequence[int] | None = None,
        start: int | None = None,
        stop: int | None = None,
        symmetries: Mapping[str, Any] | None = OMIT,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> tuple[Result, Buffers]:
        """Pool views: with `out`, whole shards written there; without, views [start, stop) as `rgba.<i>` buffers.
        symmetries: a keyloc.symmetries declaration, None for none (sent as null), OMIT for the mesh's sidecar."""
        a = _args(
            keypoints=keypoints,
            config=config,
            seed=seed,
            out=_fspath(out),
            n_views=n_views,
            mesh_id=mesh_id,
            shards=shards,
            start=start,
            stop=stop,
        )
        if symmetries is not OMIT:
            a["symmetries"] = symmetries
        return self._op("render_pool", a, None, timeout_s, retries, wait_busy_s)

    def feed(
        self,
        *,
        action: str | None = None,
        nn: str | None = None,
        name: str | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> Result:
        """Start, stop or report ("status", the service's default) this service's feeding of an NN service."""
        a = _args(action=action, nn=nn, name=name)
        return self._op("feed", a, None, timeout_s, retries, wait_busy_s)[0]


class NNClient(_Common):
    """A client of nn_server: training, prediction and checkpoints (PROTOCOL.md section 10)."""

    def train_frame(
        self,
        *,
        frame_id: str | int,
        uv: Any,
        vis: Sequence[int],
        kind: str | None = None,
        index: int | None = None,
        worker: str | None = None,
        lease: str | None = None,
        keypoints_sha256: str | None = None,
        origin: Sequence[int] | None = None,
        image_size: Sequence[int] | None = None,
        K: Any = None,
        R: Any = None,
        t: Any = None,
        z: Sequence[float] | None = None,
        box: Sequence[float] | None = None,
        px_count: int | None = None,
        echo_target: bool | None = None,
        model_config: Mapping[str, Any] | None = None,
        input: Mapping[str, Any] | None = None,
        heatmap: Mapping[str, Any] | None = None,
        train: Mapping[str, Any] | None = None,
        stream: Mapping[str, Any] | None = None,
        keypoint_names: Sequence[str] | None = None,
        image: Any = None,
        prior_uv: np.ndarray | None = None,
        prior_valid: np.ndarray | None = None,
        rgba: np.ndarray | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
        **fields: Any,
    ) -> Result:
        """One training frame (kind "frame": `image`, optional `prior_uv`/`prior_valid`) or pool view (kind
        "view": `rgba`). uv: Kx2 lists (args) or a float64 array (buffer). `fields`: further args sent as given
        (a stream job's `train_args` pass through the feeder unchecked, as the NN service validates them)."""
        a = _args(kind=kind, frame_id=frame_id, index=index, worker=worker, lease=lease)
        a.update(
            _args(keypoints_sha256=keypoints_sha256, origin=origin, image_size=image_size, K=K, R=R, t=t)
        )
        b: dict = {}
        _split("uv", uv, a, b)
        a.update(
            _args(
                z=z,
                vis=vis,
                box=box,
                px_count=px_count,
                echo_target=echo_target,
                model_config=model_config,
                input=input,
                heatmap=heatmap,
                train=train,
                stream=stream,
                keypoint_names=keypoint_names,
            )
        )
        a.update(fields)  # as given, None included (what the job's train_args hold)
        for name, value in (
            ("image", image),
            ("prior_uv", prior_uv),
            ("prior_valid", prior_valid),
            ("rgba", rgba),
        ):
            if value is not None:
                b[name] = value
        return self._op("train_frame", a, b, timeout_s, retries, wait_busy_s)[0]

    def train_status(
        self, *, timeout_s: float | None = None, retries: int | None = None, wait_busy_s: float = 0.0
    ) -> Result:
        """The trainer's progress (single network or two-stage; `stream` is the lease table)."""
        return self._op("train_status", None, None, timeout_s, retries, wait_busy_s)[0]

    def predict(
        self,
        *,
        image: Any,
        prior_uv: np.ndarray | None = None,
        prior_valid: np.ndarray | None = None,
        t: int | None = None,
        method: str | None = None,
        seed: int | None = None,
        box: Sequence[float] | None = None,
        keypoints_sha256: str | None = None,
        return_heatmaps: bool | None = None,
        return_samples: bool | None = None,
        bf16: bool | None = None,
        decoder: str | None = None,
        calibrated: bool | None = None,
        max_instances: int | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> tuple[Result, Buffers]:
        """Keypoints for one image (uint8 HxWx3 array, or protocol.service.Image for PNG/JPEG); buffers
        `heatmaps`/`samples` when asked for. `decoder`, `calibrated`, `max_instances`: two-stage models."""
        a = _args(
            decoder=decoder,
            calibrated=calibrated,
            max_instances=max_instances,
            t=t,
            box=box,
            method=method,
            seed=seed,
            keypoints_sha256=keypoints_sha256,
            return_heatmaps=return_heatmaps,
            return_samples=return_samples,
            bf16=bf16,
        )
        b: dict = {"image": image}
        if prior_uv is not None:
            b["prior_uv"] = prior_uv
        if prior_valid is not None:
            b["prior_valid"] = prior_valid
        return self._op("predict", a, b, timeout_s, retries, wait_busy_s)

    def save(
        self,
        *,
        path: str | os.PathLike,
        curve: bool | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> Result:
        """Write the model as a keyloc.ckpt checkpoint at path (the service's machine): `{"path", "step", "bytes"}`."""
        a = _args(path=_fspath(path), curve=curve)
        return self._op("save", a, None, timeout_s, retries, wait_busy_s)[0]

    def load(
        self,
        *,
        path: str | os.PathLike | None = None,
        config: Mapping[str, Any] | None = None,
        train: Mapping[str, Any] | None = None,
        stream: Mapping[str, Any] | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> tuple[Result, Buffers]:
        """Replace the model: a checkpoint (path) or a fresh one (config); `({"loaded", "source", "model"},
        buffers)`, with a two-stage model's convex hull as the buffer "hull_m". A config's `object.hull_m` is
        sent as the request buffer "hull_m" (a scanned mesh's hull is larger than a JSON header may be)."""
        bufs = None
        obj = config.get("object") if config is not None else None
        if isinstance(obj, Mapping) and "hull_m" in obj:
            obj = dict(obj)
            bufs = {"hull_m": np.ascontiguousarray(obj.pop("hull_m"), dtype=np.float64).reshape(-1, 3)}
            config = {**config, "object": obj}
        a = _args(path=_fspath(path), config=config, train=train, stream=stream)
        return self._op("load", a, bufs, timeout_s, retries, wait_busy_s)

    def train_start(
        self,
        *,
        source: str,
        minutes: float,
        pool: str | os.PathLike | None = None,
        job: Mapping[str, Any] | None = None,
        frames: int | None = None,
        ring_capacity: int | None = None,
        min_fill: int | None = None,
        lease_timeout_s: float | None = None,
        backgrounds: str | os.PathLike | None = None,
        stages: Sequence[str] | None = None,
        threads: int | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> Result:
        """Train for `minutes` from a pool or a stream; `{"started", "status"}`. threads: the threads the keypoint
        stage takes once the localiser stops (nn_server/two_stage/ops.py)."""
        a = _args(
            source=source,
            pool=_fspath(pool),
            job=job,
            ring_capacity=ring_capacity,
            min_fill=min_fill,
            lease_timeout_s=lease_timeout_s,
            minutes=minutes,
            frames=frames,
            threads=threads,
            backgrounds=_fspath(backgrounds),
            stages=stages,
        )
        return self._op("train_start", a, None, timeout_s, retries, wait_busy_s)[0]

    def train_stop(
        self, *, timeout_s: float | None = None, retries: int | None = None, wait_busy_s: float = 0.0
    ) -> Result:
        """Stop training and close the stream: `{"stopped", "status"}`."""
        return self._op("train_stop", None, None, timeout_s, retries, wait_busy_s)[0]

    def lease(
        self,
        *,
        worker: str,
        n: int | None = None,
        info: Mapping[str, Any] | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        wait_busy_s: float = 0.0,
    ) -> Result:
        """Ask for stream indices to render (not idempotent: never resent): `{"state", "lease", "indices", "job"}`."""
        a = _args(worker=worker, n=n, info=info)
        return self._op("lease", a, None, timeout_s, retries, wait_busy_s)[0]
