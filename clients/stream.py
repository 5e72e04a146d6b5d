"""`keyloc stream`: train the NN service from what scene services render (the thesis's "realTime" mode).

The client renders nothing itself. It
1. reaches (or starts) one NN service and the scene services (`--scene EP [EP ...]`, or `--workers W` started
   on loopback);
2. makes the model on the NN service (`load`: a two-stage estimator by default, or a single network from
   `train_args`; or the checkpoint at --out, to resume) and opens a stream on it (`train_start` with the job:
   mesh path and sha256, keypoint set, randomization, seed, kind "view" or "frame");
3. tells every scene service to feed the NN service (`feed`); each scene service then asks the NN service for
   indices (`lease`), renders them and sends them (`train_frame`), with the NN service's back-pressure;
4. watches: one live line (frames, steps, loss, which workers feed), a checkpoint every `save_every_s` and at the
   end, the loss curve. A scene service that stops answering is reported and the stream goes on with the others
   (its unsent indices go to them); when it answers again it is told to feed again (it rejoins). An NN service
   that stops answering ends the run within `dead_after_s` with what to do: restart it and rerun the same
   command, which resumes from the checkpoint.

Scene services started elsewhere with `python -m scene_server --feed tcp://NN:5556` (docker compose's `scene`
service, scaled with `--scale scene=N`) join the same stream without being named here.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path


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
    scene: list[str] | None = None  # endpoints of running scene services; None = start `workers` of them
    nn_for_scene: str | None = None  # the NN endpoint as the scene services reach it (default: nn)
    job_mesh: str | None = None  # the mesh path as the scene services see it (default: mesh, resolved)
    kind: str = "view"  # "view": two-stage estimator on pool views; "frame": a single network on full frames
    two_stage: dict = field(default_factory=dict)  # TwoStageConfig overrides (kind "view")
    backgrounds: str | None = None  # background photos for the NN service's compositing (kind "view")
    send_prior: bool = True
    mix_dataset: str | None = None  # kind "frame": a saved dataset whose frames are mixed in
    mix_fraction: float = 0.0
    save_every_s: float = 300.0
    status_every_s: float = 1.0
    progress: bool = True
    loss_png: str | None = None
    # kind "frame": the single network's model_config, input, heatmap, train, stream (PROTOCOL.md, load)
    train_args: dict = field(default_factory=dict)
    dead_after_s: float = 10.0  # the NN service is declared dead after this long without an answer
    ring_capacity: int = 2048
    min_fill: int = 32
    lease_timeout_s: float = 5.0


NO_FEEDER_S = 60.0  # a stream that no scene service joins within this time stops with a clear error


class StreamError(RuntimeError):
    """The stream stopped: the NN service died, no scene service could feed it, or an input is invalid."""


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


def object_geometry(lm) -> dict:
    """The model-frame geometry a two-stage model keeps (metres): diameter, bounding sphere, convex hull."""
    from keyloc.control.pool import hull_vertices
    from keyloc.convert.crop import bounding_sphere

    c, r = bounding_sphere(lm.mesh.vertices)
    return {
        "diameter_m": float(lm.diameter),
        "sphere_centre_m": [float(v) for v in c],
        "sphere_radius_m": float(r),
        "hull_m": hull_vertices(lm.mesh).tolist(),
    }


def two_stage_config(kp_json: dict, lm, overrides: dict | None = None, seed: int = 0) -> dict:
    """load's `config` for a fresh two-stage model of this object and keypoint set."""
    return {
        "kind": "two_stage",
        "keypoints": kp_json,
        "object": object_geometry(lm),
        "two_stage": dict(overrides or {}),
        "seed": int(seed),
    }


def stream_job(opts: StreamOptions, lm, kp_json: dict, cfg) -> dict:
    """What every scene service renders for this stream (PROTOCOL.md, train_start)."""
    job = {
        "kind": opts.kind,
        "mesh": {
            "path": opts.job_mesh or str(Path(opts.mesh).resolve()),
            "sha256": lm.sha256,
            "units": lm.units_chosen,
        },
        "keypoints": kp_json,
        "keypoints_sha256": kp_json["sha256"],
        "config": cfg.to_json(),
        "seed": int(opts.seed),
        "send_prior": bool(opts.send_prior),
    }
    if opts.kind == "frame" and opts.mix_dataset and opts.mix_fraction > 0:
        job.update(mix_dataset=str(Path(opts.mix_dataset).resolve()), mix_fraction=float(opts.mix_fraction))
    return job


def _fmt_status(st: dict | None, elapsed: float, feeders: dict) -> str:
    if st is None:
        return f"stream: no status yet | {elapsed:.0f} s"
    stream = st.get("stream") or {}
    parts = [f"stream: {stream.get('received', 0)} frames"]
    stages = st.get("stages")
    if stages:
        for name, s in stages.items():
            loss = s.get("loss_ema")
            parts.append(
                f"{name} {s.get('step', 0)} steps" + (f" loss {loss:.3g}" if isinstance(loss, float) else "")
            )
    else:
        loss = st.get("loss")
        parts.append(f"{st.get('step', 0)} steps" + (f" loss {loss:.3g}" if isinstance(loss, float) else ""))
    alive = sum(1 for f in feeders.values() if f["alive"])
    parts.append(f"scene {alive}/{len(feeders)} feeding")
    parts.append(f"{elapsed:.0f} s")
    return " | ".join(parts)


def stream(opts: StreamOptions) -> dict:
    """Run a stream as configured; returns a summary dict. Raises StreamError when it cannot go on."""
    from clients.services import services, start
    from keyloc.control.generate import load_keypoints_file, set_thread_env
    from keyloc.control.randomize import RandomizationConfig, for_mesh
    from keyloc.mesh import load_mesh
    from protocol.errors import ServiceTimeout

    set_thread_env()
    if opts.frames is None and opts.minutes is None:
        raise StreamError("give --frames or --minutes")
    if opts.kind not in ("view", "frame"):
        raise StreamError(f"kind must be 'view' or 'frame', got {opts.kind!r}")
    lm = load_mesh(opts.mesh, opts.units)
    kp_json, _ = load_keypoints_file(opts.keypoints, lm)
    cfg = for_mesh(opts.config or RandomizationConfig(), lm.mesh)
    try:
        svc = services(nn=opts.nn, need=("nn",))
        _scene, nn_ep = svc.__enter__()
    except ServiceTimeout as e:
        raise StreamError(f"the NN service at {opts.nn} does not answer ping ({e}); is it running?") from None
    started = []
    try:
        scene_eps = list(opts.scene or [])
        if not scene_eps:
            # workers = 0: only scene services that feed on their own (KEYLOC_FEED, docker compose) render
            for _ in range(opts.workers):
                s = start("scene_server")
                started.append(s)
                scene_eps.append(s.endpoint)
        return _run(opts, nn_ep, scene_eps, lm, kp_json, cfg)
    finally:
        for s in started:
            s.stop()
        svc.__exit__(None, None, None)


def _make_model(nn, opts: StreamOptions, out: Path, lm, kp_json: dict) -> bool:
    """Load the checkpoint at out (resume; True) or a fresh model (False) on the NN service."""
    if out.exists():
        nn.load(path=str(out.resolve()), wait_busy_s=60.0, timeout_s=120.0)
        return True
    if opts.kind == "view":
        config = two_stage_config(kp_json, lm, opts.two_stage, opts.seed)
    else:
        ta = dict(opts.train_args)
        mc = {**(ta.get("model_config") or {"name": "hourglass"}), "num_keypoints": len(kp_json["keypoints"])}
        config = {k: ta[k] for k in ("input", "heatmap", "train") if k in ta}
        config.update(
            model_config=mc,
            keypoints_sha256=kp_json["sha256"],
            keypoint_names=[k["name"] for k in kp_json["keypoints"]],
        )
        if "stream" in ta:
            config["stream"] = ta["stream"]
    nn.load(config=config, wait_busy_s=60.0, timeout_s=120.0)
    return False


def _run(opts: StreamOptions, nn_ep: str, scene_eps: list[str], lm, kp_json: dict, cfg) -> dict:
    from protocol.typed import NNClient, SceneClient

    out = Path(opts.out)
    loss_png = Path(opts.loss_png) if opts.loss_png else out.with_suffix(".loss.png")
    nn = NNClient(nn_ep, name="keyloc-stream")
    summary: dict = {
        "out": str(out),
        "loss_png": str(loss_png),
        "nn_endpoint": nn_ep,
        "scene": list(scene_eps),
    }
    history: list[tuple[int, float]] = []
    events: list[str] = []

    def say(msg: str) -> None:
        events.append(msg)
        if opts.progress:
            sys.stderr.write("\r" + msg.ljust(100) + "\n")
            sys.stderr.flush()

    resumed = _start_stream(nn, nn_ep, opts, out, lm, kp_json, cfg)
    feed_ep = opts.nn_for_scene or nn_ep
    feeders = {
        ep: {"client": SceneClient(ep, name="keyloc-stream"), "alive": False, "ever": False}
        for ep in scene_eps
    }
    for ep in scene_eps:
        if not _feed(feeders, ep, feed_ep, say):
            say(f"keyloc stream: the scene service at {ep} does not answer; going on without it")
    if not any(f["alive"] for f in feeders.values()):
        _close_all(nn, feeders)
        raise StreamError(
            f"none of the scene services {scene_eps} answers; start one (python -m scene_server)"
        )

    t0 = time.monotonic()
    watch = _Watch(opts, nn, nn_ep, out, feeders, feed_ep, say, history, t0=t0, nn_ok_at=t0)
    failure = _watch(watch)
    elapsed = time.monotonic() - t0
    _stop_feeders(feeders)
    if failure:
        _close_all(nn, feeders)
        raise StreamError(failure)
    status, res = _final_save(nn, nn_ep, out, feeders)
    _close_all(nn, feeders)
    stream_st = (status or {}).get("stream") or {}
    summary.update(
        frames_sent=int(stream_st.get("received", 0)),
        seconds=elapsed,
        resumed=resumed,
        frames_per_s=stream_st.get("received", 0) / elapsed if elapsed > 0 else 0.0,
        workers=stream_st.get("workers", {}),
        reassigned=stream_st.get("reassigned", 0),
        events=events,
        status=status,
        saved=res,
        history=history,
    )
    plot_loss(history, loss_png)
    return summary


def _start_stream(nn, nn_ep: str, opts: StreamOptions, out: Path, lm, kp_json: dict, cfg) -> bool:
    """Make the model on the NN service and open the stream (train_start); True when it resumed from out.
    Closes nn and raises StreamError when the service refuses."""
    from protocol.errors import RemoteError, ServiceTimeout

    try:
        resumed = _make_model(nn, opts, out, lm, kp_json)
        nn.train_start(
            source="stream",
            job=stream_job(opts, lm, kp_json, cfg),
            ring_capacity=opts.ring_capacity,
            min_fill=opts.min_fill,
            lease_timeout_s=opts.lease_timeout_s,
            minutes=opts.minutes if opts.minutes is not None else 7 * 24 * 60,
            frames=int(opts.frames) if opts.frames is not None else None,
            backgrounds=str(Path(opts.backgrounds).resolve())
            if opts.backgrounds and opts.kind == "view"
            else None,
            wait_busy_s=60.0,
            timeout_s=120.0,
        )
    except (RemoteError, ServiceTimeout) as e:
        nn.close()
        raise StreamError(f"the NN service at {nn_ep} could not start the stream: {e}") from None
    return resumed


def _feed(feeders: dict, ep: str, feed_ep: str, say: Callable[[str], None]) -> bool:
    """Tell the scene service at ep to feed the NN service at feed_ep; False when it does not answer. A
    service that had fed before and was lost is reported as rejoining."""
    from protocol.errors import RemoteError, ServiceTimeout

    f = feeders[ep]
    try:
        f["client"].feed(action="start", nn=feed_ep, name=ep, timeout_s=3.0, retries=1)
    except (ServiceTimeout, RemoteError):
        return False
    if f["ever"] and not f["alive"]:
        say(f"keyloc stream: the scene service at {ep} answers again and rejoins the stream")
    f["alive"] = f["ever"] = True
    return True


@dataclass
class _Watch:
    """What the watch loop of a running stream reads and updates."""

    opts: StreamOptions
    nn: object  # protocol.typed.NNClient of the NN service
    nn_ep: str
    out: Path
    feeders: dict  # endpoint -> {"client", "alive", "ever"}
    feed_ep: str  # the NN endpoint as the scene services reach it
    say: Callable[[str], None]
    history: list  # (step, loss) from every status poll
    t0: float
    nn_ok_at: float  # monotonic time of the NN service's last answer
    status: dict | None = None  # the last train_status
    saved_step: int | None = None


def _watch(w: _Watch) -> str | None:
    """Poll the stream until it ends: the frames are in, the time is up (kind "frame"), the NN service says
    it finished, or something failed. Returns the failure message, or None when the stream ended well."""
    opts = w.opts
    deadline = w.t0 + opts.minutes * 60.0 if opts.minutes is not None else None
    last_status = last_save = last_print = last_ping = w.t0
    try:
        while True:
            time.sleep(0.1)
            now = time.monotonic()
            if now - last_status >= opts.status_every_s:
                last_status = now
                stop, failure = _poll_status(w, now)
                if stop:
                    return failure
            if now - last_ping >= 1.0:
                last_ping = now
                _ping_feeders(w)
            if deadline is not None and now >= deadline and opts.kind == "frame":
                return None
            if now - last_save >= opts.save_every_s:
                last_save = now
                failure = _save_during_stream(w)
                if failure:
                    return failure
            if opts.progress and now - last_print >= 0.5:
                last_print = now
                sys.stderr.write("\r" + _fmt_status(w.status, now - w.t0, w.feeders).ljust(100))
                sys.stderr.flush()
    finally:
        if opts.progress:
            sys.stderr.write("\n")


def _silence_left_s(w: _Watch) -> float:
    """What is left of the NN service's silence budget (dead_after_s since its last answer)."""
    return w.opts.dead_after_s - (time.monotonic() - w.nn_ok_at)


def _dead_message(w: _Watch, silent_s: float) -> str:
    saved = f"last saved at step {w.saved_step}" if w.saved_step is not None else "not saved in this run"
    return (
        f"the NN service at {w.nn_ep} has not answered for {silent_s:.0f} s: it died or hangs. "
        f"Restart it and rerun the same command: training resumes from {w.out} ({saved})."
    )


def _poll_status(w: _Watch, now: float) -> tuple[bool, str | None]:
    """One train_status poll: records the loss and says whether the stream stops (True) and why (a failure
    message, or None when it is done). A poll that times out keeps the last status."""
    from protocol.errors import ServiceTimeout

    opts = w.opts
    try:
        # as for the save below: no poll waits past the silence budget
        left_s = max(0.5, min(2.0, _silence_left_s(w)))
        w.status = w.nn.train_status(timeout_s=left_s, retries=1)
        w.nn_ok_at = time.monotonic()
    except ServiceTimeout:
        if time.monotonic() - w.nn_ok_at > opts.dead_after_s:
            return True, _dead_message(w, time.monotonic() - w.nn_ok_at)
    status = w.status
    if status is None:
        return False, None
    if isinstance(status.get("loss"), int | float):
        w.history.append((int(status.get("step", 0)), float(status["loss"])))
    if status.get("error"):
        return True, f"the NN service's training failed: {status['error']}"
    stream_st = status.get("stream") or {}
    if opts.frames is not None and stream_st.get("received", 0) >= opts.frames:
        return True, None
    if not stream_st.get("workers") and now - w.t0 > NO_FEEDER_S:
        return True, (
            f"no scene service has asked the NN service at {w.nn_ep} for work in {NO_FEEDER_S:.0f} s: "
            "start one (python -m scene_server with KEYLOC_FEED, or --scene / --workers)"
        )
    if status.get("finished"):
        return True, None
    return False, None


def _ping_feeders(w: _Watch) -> None:
    """Ask every scene service whether it feeds: report the ones lost, tell the lost ones to feed again."""
    from protocol.errors import RemoteError, ServiceTimeout

    for ep, f in w.feeders.items():
        ok = True
        try:
            st = f["client"].feed(action="status", timeout_s=1.0, retries=1)
            ok = bool(st.get("feeding"))
        except (ServiceTimeout, RemoteError):
            ok = False
        if f["alive"] and not ok:
            f["alive"] = False
            n_alive = sum(1 for g in w.feeders.values() if g["alive"])
            w.say(
                f"keyloc stream: the scene service at {ep} stopped answering; the stream goes on with "
                f"{n_alive} other(s), which take over its unsent frames"
            )
        elif not f["alive"]:
            _feed(w.feeders, ep, w.feed_ep, w.say)


def _save_during_stream(w: _Watch) -> str | None:
    """The periodic checkpoint; returns the failure message when the NN service is dead or cannot save."""
    from protocol.errors import RemoteError, ServiceTimeout

    try:
        # a checkpoint of the two-stage model takes well under a second; a silent service is dead.
        # The save waits only for what is left of the silence budget, so a service that died just
        # before it is reported dead_after_s after its last answer, not dead_after_s after the save
        left_s = max(1.0, _silence_left_s(w))
        res = w.nn.save(path=str(w.out.resolve()), wait_busy_s=30.0, timeout_s=left_s, retries=1)
        w.saved_step = res.get("step")
        w.nn_ok_at = time.monotonic()
    except ServiceTimeout:
        return _dead_message(w, time.monotonic() - w.nn_ok_at)
    except RemoteError as e:
        return f"the NN service at {w.nn_ep} could not save {w.out}: {e}"
    return None


def _stop_feeders(feeders: dict) -> None:
    from protocol.errors import RemoteError, ServiceTimeout

    for f in feeders.values():
        try:
            f["client"].feed(action="stop", timeout_s=2.0, retries=1)
        except (ServiceTimeout, RemoteError):
            pass


def _final_save(nn, nn_ep: str, out: Path, feeders: dict) -> tuple[dict | None, dict]:
    """Stop training, read the last status and save the checkpoint; returns (status, save result). Closes
    every client and raises StreamError when the NN service cannot."""
    from protocol.errors import RemoteError, ServiceTimeout

    try:
        nn.train_stop(timeout_s=30.0)
        status = nn.train_status(timeout_s=5.0)
        res = nn.save(path=str(out.resolve()), wait_busy_s=120.0, timeout_s=120.0)
    except (ServiceTimeout, RemoteError) as e:
        _close_all(nn, feeders)
        raise StreamError(f"the NN service at {nn_ep} could not save the checkpoint: {e}") from e
    return status, res


def _close_all(nn, feeders: dict) -> None:
    nn.close()
    for f in feeders.values():
        f["client"].close()


def options_from_args(args, config) -> StreamOptions:
    train_args = json.loads(Path(args.nn_config).read_text()) if getattr(args, "nn_config", None) else {}
    if not isinstance(train_args, dict):
        raise StreamError(f"{args.nn_config}: must hold a JSON object")
    two_stage = json.loads(Path(args.two_stage).read_text()) if getattr(args, "two_stage", None) else {}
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
        scene=args.scene,
        nn_for_scene=getattr(args, "nn_for_scene", None),
        job_mesh=getattr(args, "job_mesh", None),
        kind=args.kind,
        two_stage=two_stage,
        backgrounds=args.backgrounds,
        mix_dataset=args.mix,
        mix_fraction=args.mix_fraction,
        save_every_s=args.save_every,
        progress=not args.no_progress,
        train_args=train_args,
    )


__all__ = ["StreamOptions", "StreamError", "stream", "plot_loss", "two_stage_config", "object_geometry"]
