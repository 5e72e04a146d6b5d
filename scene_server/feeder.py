"""The scene service feeds an NN service (the thesis's Unity -> Python direction): it asks the NN service for work
(`lease`: which stream indices to render, and the job: mesh, keypoints, randomization, seed, kind), renders them
and sends each with `train_frame`. Any number of scene services, on any hosts, can feed one NN service this way;
the NN service's lease table (nn_server/two_stage/session.py) makes sure that every index arrives once.

- kind "view": pool views (keyloc/control/pool.py), for the two-stage estimator, which composites them;
- kind "frame": full randomized frames (keyloc/control/groundtruth.py), for the single full-image or crop
  networks.

One thread renders while a second one holds the previous frame in flight (a frame refused because the trainer's
intake is full is resent after `retry_after_ms`: the back-pressure). A silent NN service (a timeout) is retried
every second: the feeder waits for it to come back rather than exiting, so a restarted NN service is fed again.
"""

from __future__ import annotations

import logging
import os
import queue
import socket
import threading
import time

import numpy as np

from keyloc.formats.pool import PoolView

log = logging.getLogger("keyloc.scene.feeder")
LEASE_SIZE = 8


def view_frame_args(view, job: dict, worker: str, lease: str) -> tuple[dict, dict]:
    """(args, buffers) of the train_frame that carries one pool view (PROTOCOL.md, train_frame kind "view")."""
    rec = PoolView.record(view)  # the view's fields as the pool index writes them, less the patch's size
    del rec["size"]
    args = {
        "kind": "view",
        "frame_id": f"{job.get('job_id', '')}:{view.index}",
        "index": rec.pop("index"),
        "worker": worker,
        "lease": lease,
        "keypoints_sha256": job.get("keypoints_sha256", ""),
        **rec,
    }
    return args, {"rgba": np.ascontiguousarray(view.rgba)}


def frame_request(frame_id: str, K, uv, vis, image, prior_uv, prior_valid, extra: dict) -> tuple[dict, dict]:
    """(args, buffers) of the train_frame that carries one full frame (PROTOCOL.md, train_frame kind "frame")."""
    args = dict(extra)
    args.update(
        kind="frame",
        frame_id=frame_id,
        K=np.asarray(K, np.float64).tolist(),
        uv=np.asarray(uv, np.float64).tolist(),
        vis=[int(v) for v in vis],
    )
    buffers: dict = {"image": np.ascontiguousarray(image, dtype=np.uint8)}
    if prior_uv is not None:
        buffers["prior_uv"] = np.ascontiguousarray(prior_uv, dtype=np.float64)
        buffers["prior_valid"] = np.ascontiguousarray(prior_valid, dtype=bool)
    return args, buffers


def mix_source(dataset: str | None, fraction: float):
    """(Dataset, its finished frames) of a saved keyloc dataset to mix into a frame stream, or None."""
    if not dataset or fraction <= 0:
        return None
    from keyloc.formats.bop_reader import Dataset

    ds = Dataset(dataset)
    frames = ds.frames()
    if not frames:
        raise ValueError(f"{dataset}: no finished frames to mix in")
    if ds.frame(*frames[0]).instances[0].uv is None:
        raise ValueError(f"{dataset}: no scene_kp.json (keypoint ground truth): cannot mix it in")
    return ds, frames


def mixed_frame(mix, seed: int, index: int, fraction: float, kp_xyz: np.ndarray):
    """A saved frame for stream index `index` (chosen by the stream seed and the index only), or None:
    (K, uv, vis, image, prior_uv, prior_valid, bbox_obj)."""
    if mix is None:
        return None
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, 1]))
    if rng.uniform() >= fraction:
        return None
    from keyloc.camera import project
    from keyloc.control.groundtruth import inside_image

    ds, frames = mix
    f = ds.frame(*frames[int(rng.integers(len(frames)))])
    inst = f.instances[0]
    img = ds.load_rgb(f)
    prior_uv = prior_valid = None
    if inst.prior_R is not None:
        puv, pz = project(kp_xyz, f.K, inst.prior_R, inst.prior_t)
        prior_valid = (pz > 0) & inside_image(puv, img.shape[1], img.shape[0])
        prior_uv = np.where(np.isfinite(puv), puv, 0.0)
    box = inst.bbox_obj if inst.bbox_obj is not None else [-1, -1, -1, -1]
    return f.K, inst.uv, inst.vis, img, prior_uv, prior_valid, box


class JobRenderer:
    """Renders the views or frames of one job (mesh loaded from its path and checked against its sha256)."""

    def __init__(self, job: dict) -> None:
        from keyloc.control.randomize import RandomizationConfig
        from keyloc.keypoints import from_json, validate_against_mesh
        from keyloc.mesh import load_mesh

        self.job = job
        mesh = job["mesh"]
        lm = load_mesh(mesh["path"], mesh.get("units", "auto"))
        if mesh.get("sha256") and lm.sha256 != mesh["sha256"]:
            raise ValueError(
                f"job mesh {mesh['path']}: sha256 {lm.sha256[:12]}... is not the job's {mesh['sha256'][:12]}..."
            )
        ks = from_json(job["keypoints"])
        validate_against_mesh(ks, lm)
        self.kind = job.get("kind", "view")
        self.config = RandomizationConfig.from_json(job["config"])
        self.seed = int(job.get("seed", 0))
        self.mesh = lm.mesh
        self.kp = ks.xyz
        if self.kind == "view":
            from keyloc.control.pool import ViewRenderer
            from keyloc.generate.symmetry import find_declaration

            # a declared symmetry (the sidecar next to the mesh) relabels every view, as render_pool does
            self.vr = ViewRenderer(lm.mesh, ks.xyz, self.config, self.seed, symmetries=find_declaration(lm))
            self.renderer = None
        else:
            from keyloc.render.renderer import Renderer

            self.vr = None
            self.renderer = Renderer(self.config.width, self.config.height)

    def request(self, index: int, worker: str, lease: str) -> tuple[dict, dict]:
        if self.vr is not None:
            return view_frame_args(self.vr.view(index), self.job, worker, lease)
        from keyloc.control.groundtruth import render_frame
        from keyloc.control.randomize import sample_frame

        params = sample_frame(self.config, self.seed, index)
        gt = render_frame(
            self.renderer, params, self.mesh, self.kp, background_dir=self.config.background_dir
        )
        inst = gt.instances[0]
        prior = (inst.prior_uv, inst.prior_valid) if self.job.get("send_prior") else (None, None)
        b = inst.bbox_obj
        extra = {
            **(self.job.get("train_args") or {}),
            "index": int(index),
            "worker": worker,
            "lease": lease,
            "keypoints_sha256": self.job.get("keypoints_sha256", ""),
        }
        if b[2] > 0:
            extra["box"] = [float(b[0]), float(b[1]), float(b[0] + b[2]), float(b[1] + b[3])]
        return frame_request(
            f"{self.job.get('job_id', '')}:{index}", gt.K, inst.uv, inst.vis, gt.rgb, *prior, extra
        )

    def close(self) -> None:
        if self.vr is not None:
            self.vr.close()
        if self.renderer is not None:
            self.renderer.close()


class Feeder:
    """The feeding loop of one scene service (module doc)."""

    def __init__(self, nn_endpoint: str, name: str | None = None, lease_size: int = LEASE_SIZE) -> None:
        self.nn_endpoint = nn_endpoint
        self.name = name or f"{socket.gethostname()}:{os.getpid()}"
        self.lease_size = lease_size
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.refused = 0
        self.rendered = 0
        self.error: str | None = None
        self.state = "starting"
        self.job_id: str | None = None
        self.last_nn_contact: float | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="keyloc-feeder", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def status(self) -> dict:
        return {
            "feeding": self.alive(),
            "nn": self.nn_endpoint,
            "worker": self.name,
            "state": self.state,
            "job_id": self.job_id,
            "rendered": self.rendered,
            "sent": self.sent,
            "refused": self.refused,
            "error": self.error,
            "nn_silent_s": None if self.last_nn_contact is None else time.monotonic() - self.last_nn_contact,
        }

    def _send_loop(self, inflight: queue.Queue, failed: threading.Event) -> None:
        from protocol.errors import RemoteError, ServiceTimeout
        from protocol.typed import NNClient

        client = NNClient(self.nn_endpoint, name=f"keyloc-feeder-{os.getpid()}")
        try:
            while True:
                item = inflight.get()
                if item is None:
                    return
                args, buffers = item
                while not self._stop.is_set():
                    try:
                        res = client.train_frame(**args, **buffers, timeout_s=10.0, retries=2)
                    except ServiceTimeout as e:
                        self.error = f"NN service silent: {e}"
                        failed.set()
                        return
                    except RemoteError as e:
                        self.error = f"NN service refused frame {args.get('frame_id')}: {e}"
                        failed.set()
                        return
                    self.last_nn_contact = time.monotonic()
                    if res.get("accepted", True):
                        self.sent += 1
                        break
                    self.refused += 1
                    time.sleep(max(1, int(res.get("retry_after_ms", 100))) * 1e-3)
        finally:
            client.close()

    def _run(self) -> None:
        from protocol.errors import RemoteError, ServiceTimeout
        from protocol.typed import NNClient

        client = NNClient(self.nn_endpoint, name=f"keyloc-feeder-{os.getpid()}")
        renderer: JobRenderer | None = None
        inflight: queue.Queue = queue.Queue(maxsize=1)
        failed = threading.Event()
        sender = threading.Thread(target=self._send_loop, args=(inflight, failed), daemon=True)
        sender.start()
        info = {"pid": os.getpid(), "host": socket.gethostname()}
        try:
            while not self._stop.is_set():
                if failed.is_set():  # the sender lost the NN service: start a fresh sender once it answers
                    self.state = "waiting for the NN service"
                    try:
                        client.ping(timeout_s=1.0, retries=1)
                    except ServiceTimeout:
                        time.sleep(1.0)
                        continue
                    failed.clear()
                    inflight = queue.Queue(maxsize=1)
                    sender = threading.Thread(target=self._send_loop, args=(inflight, failed), daemon=True)
                    sender.start()
                try:
                    res = client.lease(worker=self.name, n=self.lease_size, info=info, timeout_s=5.0)
                except ServiceTimeout:
                    self.state = "waiting for the NN service"
                    time.sleep(1.0)
                    continue
                except RemoteError as e:
                    self.error = str(e)
                    self.state = "error"
                    time.sleep(1.0)
                    continue
                self.last_nn_contact = time.monotonic()
                if res.get("state") != "open":
                    self.state = {"none": "idle", "wait": "waiting for work"}.get(
                        res.get("state"), res.get("state")
                    )
                    time.sleep(res.get("retry_after_ms", 500) * 1e-3)
                    continue
                job = res["job"]
                if renderer is None or renderer.job.get("job_id") != job.get("job_id"):
                    if renderer is not None:
                        renderer.close()
                    try:
                        renderer = JobRenderer(job)
                    except Exception as e:  # a job this service cannot render: say why, keep serving
                        self.error = f"cannot render the job: {type(e).__name__}: {e}"
                        self.state = "error"
                        renderer = None
                        time.sleep(2.0)
                        continue
                    self.job_id = job.get("job_id")
                self.state = "feeding"
                for idx in res["indices"]:
                    if self._stop.is_set() or failed.is_set():
                        break
                    args, buffers = renderer.request(int(idx), self.name, res["lease"])
                    self.rendered += 1
                    while not self._stop.is_set() and not failed.is_set():
                        try:
                            inflight.put((args, buffers), timeout=0.2)
                            break
                        except queue.Full:
                            continue
        except Exception as e:  # keep the scene service alive; feed status reports it
            log.exception("feeder failed")
            self.error = f"{type(e).__name__}: {e}"
            self.state = "error"
        finally:
            try:
                inflight.put(None, timeout=1.0)
            except queue.Full:
                pass
            sender.join(timeout=5.0)
            client.close()
            if renderer is not None:
                renderer.close()
            self.state = "stopped"
