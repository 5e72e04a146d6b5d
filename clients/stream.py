"""Synchronous streaming training (the thesis's "realTime" mode, without its limits).

Scene workers (processes, one Renderer each, torch never imported) render randomized frames and send each to
the NN service with `train_frame`; the service trains from a replay ring on its own thread. In each worker a
sender thread holds the frame in flight while the next one renders. When the service answers
`accepted: false` (its intake queue is full), the worker waits `retry_after_ms` and sends the frame again.
Several workers, or several `keyloc stream` runs, can feed one service.

Frame `i` of a stream is `sample_frame(config, seed, i)`; worker w of W sends i = w, w + W, ... Optionally a
fraction of the frames come from a saved keyloc dataset instead (`mix_dataset`, `mix_fraction`).

The main process prints one live line (frames sent, frames/s, training steps/s, loss, fresh-sample fraction),
saves a checkpoint every `save_every_s` and at the end, and writes a loss-curve PNG. If the NN service stops
answering, or a worker dies, it says which side died and what to do; rerunning the same command resumes from the
checkpoint (`load`) and the trainer refills its replay ring before it trains again.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# the reply fields of train_frame (CONTRACTS.md): ok, accepted, retry_after_ms
DEFAULT_RETRY_MS = 50


@dataclass
class StreamJob:
    """What a scene worker needs (picklable)."""

    mesh_path: str
    units: str
    keypoints_xyz: list
    config: dict
    seed: int
    nn_endpoint: str
    send_prior: bool = True
    mix_dataset: str | None = None
    mix_fraction: float = 0.0
    image_encoding: str = "raw"  # "raw" (uint8 array) or "png"
    timeout_s: float = 10.0
    extra_args: dict = field(default_factory=dict)  # added to every train_frame (see train_frame_request)


@dataclass
class StreamOptions:
    mesh: str
    keypoints: str
    out: str
    frames: int | None = None
    minutes: float | None = None
    workers: int = 1
    seed: int = 0
    units: str = "auto"
    config: object = None  # RandomizationConfig
    nn: str | None = None  # endpoint; None = start one on loopback
    send_prior: bool = True
    mix_dataset: str | None = None
    mix_fraction: float = 0.0
    save_every_s: float = 300.0
    status_every_s: float = 1.0
    progress: bool = True
    loss_png: str | None = None
    # added to every train_frame: model_config, input, heatmap, train, stream (used by the NN service when the
    # frame creates its model), echo_target; keypoints_sha256 and keypoint_names are always sent
    train_args: dict = field(default_factory=dict)
    keep_replies: bool = False  # summary["replies"]: every accepted train_frame result
    dead_after_s: float = 30.0  # the NN service is declared dead after this long without an answer


class StreamError(RuntimeError):
    """The stream stopped: the NN service or a scene worker died, or an input is invalid."""


def train_frame_request(
    frame_id: str,
    K: np.ndarray,
    uv: np.ndarray,
    vis: np.ndarray,
    image: np.ndarray,
    prior_uv: np.ndarray | None = None,
    prior_valid: np.ndarray | None = None,
    encoding: str = "raw",
    extra_args: dict | None = None,
) -> tuple[dict, dict]:
    """(args, buffers) of one train_frame request (PROTOCOL.md (train_frame)): frame_id, K, uv, vis in args;
    the image as buffer "image" (a raw uint8 array, or PNG); prior_uv (float64 [K, 2]) and prior_valid
    (bool [K]) as buffers. `extra_args` (model_config, input, train, stream, keypoints_sha256, keypoint_names,
    echo_target) are added as they are."""
    args = dict(extra_args or {})
    args.update(
        frame_id=frame_id,
        K=np.asarray(K, np.float64).tolist(),
        uv=np.asarray(uv, np.float64).tolist(),
        vis=[int(v) for v in vis],
    )
    if encoding == "png":
        from protocol.service import Image

        buffers: dict = {"image": Image(np.ascontiguousarray(image), "png")}
    else:
        buffers = {"image": np.ascontiguousarray(image, dtype=np.uint8)}
    if prior_uv is not None:
        buffers["prior_uv"] = np.ascontiguousarray(prior_uv, dtype=np.float64)
        buffers["prior_valid"] = np.ascontiguousarray(prior_valid, dtype=bool)
    return args, buffers


def send_frame(
    client, args: dict, buffers: dict, stop: threading.Event | None = None, timeout_s: float = 10.0
):
    """Send until accepted. Returns (result, n_refusals, seconds waited). Raises ServiceTimeout/RemoteError."""
    refused, waited = 0, 0.0
    while True:
        result, _ = client.call("train_frame", args, buffers, timeout_s=timeout_s)
        if result.get("accepted", True):
            return result, refused, waited
        refused += 1
        dt = max(1, int(result.get("retry_after_ms", DEFAULT_RETRY_MS))) / 1000.0
        if stop is not None and stop.is_set():
            return result, refused, waited
        time.sleep(dt)
        waited += dt


# ---------------------------------------------------------------------------------------------------------
# scene worker


def _mix_source(job: StreamJob):
    if not job.mix_dataset or job.mix_fraction <= 0:
        return None
    from scene_server.control.bop_reader import Dataset

    ds = Dataset(job.mix_dataset)
    frames = ds.frames()
    if not frames:
        raise StreamError(f"{job.mix_dataset}: no finished frames to mix in")
    first = ds.frame(*frames[0])
    if first.instances[0].uv is None:
        raise StreamError(f"{job.mix_dataset}: no scene_kp.json (keypoint ground truth): cannot mix it in")
    return ds, frames


def _mixed_frame(job: StreamJob, mix, index: int):
    """A saved frame for stream index `index`, or None (decided by the stream seed and index only)."""
    if mix is None:
        return None
    rng = np.random.default_rng(np.random.SeedSequence([job.seed, index, 1]))
    if rng.uniform() >= job.mix_fraction:
        return None
    ds, frames = mix
    s, i = frames[int(rng.integers(len(frames)))]
    f = ds.frame(s, i)
    inst = f.instances[0]
    prior = None
    if job.send_prior and inst.prior_R is not None:
        from scene_server.camera import project

        kp = np.asarray(job.keypoints_xyz, np.float64)
        puv, pz = project(kp, f.K, inst.prior_R, inst.prior_t)
        img = ds.load_rgb(f)
        h, w = img.shape[:2]
        valid = (
            (pz > 0)
            & np.isfinite(puv).all(axis=1)
            & (puv[:, 0] >= -0.5)
            & (puv[:, 0] < w - 0.5)
            & (puv[:, 1] >= -0.5)
            & (puv[:, 1] < h - 0.5)
        )
        prior = (np.where(np.isfinite(puv), puv, 0.0), valid)
        return f"mix:{s}:{i}:{index}", f.K, inst.uv, inst.vis, img, prior
    return f"mix:{s}:{i}:{index}", f.K, inst.uv, inst.vis, ds.load_rgb(f), prior


def stream_worker(wid: int, n_workers: int, job: StreamJob, stop, out_q, max_index: int | None) -> None:
    """Render frames wid, wid + n_workers, ... and send them; report to out_q until `stop` is set."""
    from scene_server.control.generate import set_thread_env

    set_thread_env(overwrite=True)
    try:
        import cv2

        cv2.setNumThreads(1)
        from protocol.client import Client
        from protocol.errors import RemoteError, ServiceTimeout
        from scene_server.control.groundtruth import render_frame
        from scene_server.control.randomize import RandomizationConfig, sample_frame
        from scene_server.mesh import load_mesh
        from scene_server.render import Renderer

        cfg = RandomizationConfig.from_json(job.config)
        mesh = load_mesh(job.mesh_path, job.units).mesh
        kp = np.asarray(job.keypoints_xyz, np.float64)
        renderer = Renderer(cfg.width, cfg.height)
        mix = _mix_source(job)
    except Exception as e:  # report start-up failures to the main process, which prints them
        out_q.put(("error", wid, f"scene worker {wid} could not start: {type(e).__name__}: {e}"))
        return

    inflight: queue.Queue = queue.Queue(maxsize=1)
    failed = threading.Event()

    def sender() -> None:
        client = Client(job.nn_endpoint, name=f"keyloc-stream-w{wid}")
        try:
            while True:
                item = inflight.get()
                if item is None:
                    return
                frame_id, args, buffers, t_render = item
                t0 = time.monotonic()
                try:
                    result, refused, waited = send_frame(client, args, buffers, stop, job.timeout_s)
                except ServiceTimeout as e:
                    failed.set()
                    out_q.put(("nn_dead", wid, str(e)))
                    return
                except RemoteError as e:
                    failed.set()
                    out_q.put(("error", wid, f"nn_server refused frame {frame_id}: {e}"))
                    return
                out_q.put(("sent", wid, frame_id, refused, waited, time.monotonic() - t0, t_render, result))
        finally:
            client.close()

    th = threading.Thread(target=sender, name=f"sender-{wid}", daemon=True)
    th.start()
    index = wid
    try:
        while not stop.is_set() and not failed.is_set() and (max_index is None or index < max_index):
            t0 = time.monotonic()
            mixed = _mixed_frame(job, mix, index)
            if mixed is not None:
                frame_id, K, uv, vis, image, prior = mixed
            else:
                params = sample_frame(cfg, job.seed, index)
                gt = render_frame(renderer, params, mesh, kp, background_dir=cfg.background_dir)
                inst = gt.instances[0]
                frame_id, K, uv, vis, image = f"{job.seed}:{index}", gt.K, inst.uv, inst.vis, gt.rgb
                prior = (inst.prior_uv, inst.prior_valid) if job.send_prior else None
            args, buffers = train_frame_request(
                frame_id,
                K,
                uv,
                vis,
                image,
                *(prior or (None, None)),
                encoding=job.image_encoding,
                extra_args=job.extra_args,
            )
            t_render = time.monotonic() - t0
            # blocks while the previous frame is still in flight: at most one rendered frame waits
            while not stop.is_set() and not failed.is_set():
                try:
                    inflight.put((frame_id, args, buffers, t_render), timeout=0.1)
                    break
                except queue.Full:
                    continue
            index += n_workers
    except Exception as e:
        out_q.put(("error", wid, f"scene worker {wid} failed at frame {index}: {type(e).__name__}: {e}"))
    finally:
        while True:
            try:
                inflight.put(None, timeout=0.1)
                break
            except queue.Full:
                if failed.is_set() or not th.is_alive():
                    break
        # a normal end lets the last frame arrive; a stop or a dead service does not wait for its retries
        th.join(timeout=2.0 if stop.is_set() or failed.is_set() else job.timeout_s * 3 + 5)
        renderer.close()
        out_q.put(("done", wid))


# ---------------------------------------------------------------------------------------------------------
# main side


def _fmt_status(sent, fps, st: dict | None, elapsed) -> str:
    if st is None:
        return f"stream: {sent} frames sent ({fps:.1f}/s) | trainer: no status yet | {elapsed:.0f} s"
    steps = st.get("step", 0)
    sps = st.get("steps_per_s")
    loss = st.get("loss")
    fresh = st.get("fresh_fraction")
    ring = st.get("ring") or {}
    parts = [
        f"stream: {sent} frames sent ({fps:.1f}/s)",
        f"{steps} steps ({sps:.2f}/s)" if isinstance(sps, int | float) else f"{steps} steps",
        f"loss {loss:.4g}" if isinstance(loss, int | float) else "loss -",
        f"fresh {fresh:.0%}" if isinstance(fresh, int | float) else "fresh -",
    ]
    if isinstance(ring, dict) and "size" in ring:
        parts.append(f"ring {ring['size']}/{ring.get('capacity', '?')}")
    parts.append(f"{elapsed:.0f} s")
    return " | ".join(parts)


def plot_loss(history: list[tuple[int, float]], path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if history:
        s, loss = zip(*history)
        ax.plot(s, loss, lw=1.2)
    ax.set_xlabel("training step")
    ax.set_ylabel("loss")
    ax.set_yscale("log" if history and min(x for _, x in history) > 0 else "linear")
    ax.set_title("keyloc stream: training loss")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name("." + path.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def stream(opts: StreamOptions) -> dict:
    """Run a stream as configured; returns a summary dict. Raises StreamError when a side dies."""
    from clients.services import services
    from protocol.errors import ServiceTimeout
    from scene_server.control.generate import load_keypoints_file, set_thread_env
    from scene_server.control.randomize import RandomizationConfig, for_mesh
    from scene_server.mesh import load_mesh

    set_thread_env()
    if opts.frames is None and opts.minutes is None:
        raise StreamError("give --frames or --minutes")
    lm = load_mesh(opts.mesh, opts.units)
    kp_json, kp_xyz = load_keypoints_file(opts.keypoints, lm)
    cfg = for_mesh(opts.config or RandomizationConfig(), lm.mesh)
    svc = services(nn=opts.nn, need=("nn",))
    try:
        _scene_ep, nn_ep = svc.__enter__()
    except ServiceTimeout as e:
        raise StreamError(f"the NN service at {opts.nn} does not answer ping ({e}); is it running?") from None
    try:
        return _run(opts, nn_ep, kp_json, kp_xyz, cfg)
    finally:
        svc.__exit__(None, None, None)


def _run(opts: StreamOptions, nn_ep: str, kp_json: dict, kp_xyz: np.ndarray, cfg) -> dict:
    """The stream proper, against a reachable NN service at nn_ep."""
    from protocol.client import Client
    from protocol.errors import RemoteError, ServiceTimeout

    out = Path(opts.out)
    loss_png = Path(opts.loss_png) if opts.loss_png else out.with_suffix(".loss.png")
    history: list[tuple[int, float]] = []
    summary: dict = {"out": str(out), "loss_png": str(loss_png), "nn_endpoint": nn_ep}
    ctl = Client(nn_ep, name="keyloc-stream")
    resumed = False
    if out.exists():
        load_args = {"path": str(out.resolve())}
        for name in ("stream", "train"):
            if isinstance(opts.train_args.get(name), dict):
                load_args[name] = opts.train_args[name]
        ctl.call("load", load_args, wait_busy_s=60.0)
        resumed = True
    extra = dict(opts.train_args)
    extra.setdefault("keypoints_sha256", kp_json["sha256"])
    extra.setdefault("keypoint_names", [k["name"] for k in kp_json["keypoints"]])
    job = StreamJob(
        mesh_path=str(opts.mesh),
        units=opts.units,
        keypoints_xyz=kp_xyz.tolist(),
        config=cfg.to_json(),
        seed=opts.seed,
        nn_endpoint=nn_ep,
        send_prior=opts.send_prior,
        mix_dataset=opts.mix_dataset,
        mix_fraction=opts.mix_fraction,
        extra_args=extra,
    )
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    out_q = ctx.Queue()
    procs = [
        ctx.Process(
            target=stream_worker,
            args=(w, opts.workers, job, stop, out_q, opts.frames),
            name=f"keyloc-scene-worker-{w}",
            daemon=True,
        )
        for w in range(opts.workers)
    ]
    for p in procs:
        p.start()
    t0 = time.monotonic()
    deadline = t0 + opts.minutes * 60.0 if opts.minutes is not None else None
    sent = refused = 0
    sent_times: list[float] = []
    done: set[int] = set()
    status = None
    last_status = last_save = last_print = status_ok_at = t0
    failure: str | None = None
    fresh_frames = 0
    replies: list[dict] = []
    try:
        while True:
            now = time.monotonic()
            try:
                msg = out_q.get(timeout=0.1)
            except queue.Empty:
                msg = None
            if msg is not None:
                kind = msg[0]
                if kind == "sent":
                    sent += 1
                    refused += msg[3]
                    sent_times.append(time.monotonic())
                    if not str(msg[2]).startswith("mix:"):
                        fresh_frames += 1
                    if opts.keep_replies:
                        replies.append(msg[7])
                elif kind == "done":
                    done.add(msg[1])
                elif kind == "nn_dead":
                    failure = (
                        f"the NN service at {nn_ep} stopped answering ({msg[2]}). It died or hangs. "
                        f"Restart it and rerun the same command: training resumes from {out} "
                        f"(last saved {'at step ' + str(summary.get('saved_step')) if summary.get('saved_step') is not None else 'never in this run'})."
                    )
                    break
                elif kind == "error":
                    failure = msg[2]
                    break
            for w, p in enumerate(procs):
                if w not in done and p.exitcode is not None and p.exitcode != 0:
                    failure = (
                        f"scene worker {w} (pid {p.pid}) died with exit code {p.exitcode}; the NN "
                        f"service is unaffected. Rerun the command to continue."
                    )
            if failure:
                break
            if len(done) == len(procs):
                break
            if opts.frames is not None and sent >= opts.frames:
                break
            if deadline is not None and now >= deadline:
                break
            if now - last_status >= opts.status_every_s:
                last_status = now
                try:
                    status, _ = ctl.call("train_status", {}, timeout_s=5.0, retries=1)
                    status_ok_at = time.monotonic()
                except ServiceTimeout as e:
                    # a busy service (building its model, a long save) may miss a poll; silence for
                    # dead_after_s means it is gone (60 s before its first answer: the model may be building)
                    limit = opts.dead_after_s if status is not None else max(opts.dead_after_s, 60.0)
                    if time.monotonic() - status_ok_at > limit:
                        failure = (
                            f"the NN service at {nn_ep} has not answered train_status for "
                            f"{limit:.0f} s ({e}). It died or hangs; restart it and rerun the "
                            f"same command to resume from {out}."
                        )
                        break
                if status is not None and isinstance(status.get("loss"), int | float):
                    history.append((int(status.get("step", 0)), float(status["loss"])))
            if now - last_save >= opts.save_every_s:
                last_save = now
                try:
                    res, _ = ctl.call("save", {"path": str(out.resolve())}, wait_busy_s=60.0)
                except (ServiceTimeout, RemoteError) as e:
                    failure = f"the NN service at {nn_ep} could not save {out}: {e}"
                    break
                summary["saved_step"] = res.get("step")
            if opts.progress and now - last_print >= 0.5:
                last_print = now
                recent = [t for t in sent_times if t > now - 10.0]
                fps = len(recent) / min(10.0, max(now - t0, 1e-6))
                sys.stderr.write("\r" + _fmt_status(sent, fps, status, now - t0).ljust(100))
                sys.stderr.flush()
    finally:
        stop.set()
        for p in procs:
            p.join(timeout=30 if failure is None else 3)
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
        if opts.progress:
            sys.stderr.write("\n")
    elapsed = time.monotonic() - t0
    summary.update(
        frames_sent=sent,
        refusals=refused,
        seconds=elapsed,
        resumed=resumed,
        frames_per_s=sent / elapsed if elapsed > 0 else 0.0,
        fresh_frames=fresh_frames,
        workers=opts.workers,
    )
    if failure:
        ctl.close()
        raise StreamError(failure)
    try:
        status, _ = ctl.call("train_status", {}, timeout_s=5.0)
        if isinstance(status.get("loss"), int | float):
            history.append((int(status.get("step", 0)), float(status["loss"])))
        res, _ = ctl.call("save", {"path": str(out.resolve())}, wait_busy_s=120.0)
    except (ServiceTimeout, RemoteError) as e:
        raise StreamError(f"the NN service at {nn_ep} could not save the checkpoint: {e}") from e
    finally:
        ctl.close()
    summary.update(status=status, saved=res, history=history, replies=replies)
    plot_loss(history, loss_png)
    return summary


def options_from_args(args, config) -> StreamOptions:
    import json

    train_args = json.loads(Path(args.nn_config).read_text()) if getattr(args, "nn_config", None) else {}
    if not isinstance(train_args, dict):
        raise StreamError(f"{args.nn_config}: must hold a JSON object")
    return StreamOptions(
        mesh=args.mesh,
        keypoints=args.keypoints,
        out=args.out,
        frames=args.frames,
        minutes=args.minutes,
        workers=args.workers,
        seed=args.seed,
        units=args.units,
        config=config,
        nn=args.nn,
        mix_dataset=args.mix,
        mix_fraction=args.mix_fraction,
        save_every_s=args.save_every,
        progress=not args.no_progress,
        train_args=train_args,
    )


__all__ = ["StreamOptions", "StreamError", "stream", "train_frame_request", "send_frame", "plot_loss"]
