"""Streaming training: what the socket costs, and what the live renderer delivers.

(a) a real nn_server process fed pre-rendered frames over ZeroMQ (train_frame) by a separate feeder process;
(b) the same OnlineTrainer (same model, trainer and stream config, 1 torch thread) fed the same frames in this
    process, by a feeder thread calling submit();
    figure: steps/s of (a) / steps/s of (b), goal >= 0.95 (the socket must not slow training down);
    (a) and (b) alternate A B A B and the ratio is the median of the pairs (2 shared cores: a lone measurement
    in a quiet moment would look better than it is);
(scale-out, scene services feeding one trainer: bench/scale.py).

Model: the default hourglass (1 stack, 64 features), 128x128 input, batch 8; frames 160x120.

    python bench/stream.py             # about 3 minutes
    python bench/stream.py --quick     # about 40 s
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, emit  # noqa: E402

from keyloc.render.gl import one_thread_env  # noqa: E402

one_thread_env()

N_FRAMES = 32
NN_CFG = {
    "model_config": {"name": "hourglass"},
    "input": {"height": 128, "width": 128},
    "train": {"augment": False, "batch_size": 8},
    "stream": {"min_fill": 16, "ring_capacity": 64, "intake_max": 8},
}

FEEDER = r"""
import sys, time, numpy as np
sys.path.insert(0, sys.argv[3])
from protocol.typed import NNClient
from scene_server.feeder import frame_request
d = np.load(sys.argv[2], allow_pickle=False)
imgs, uvs, viss, K = d["images"], d["uv"], d["vis"], d["K"]
c = NNClient(sys.argv[1])
i = 0
extra = {k: v for k, v in __import__("json").loads(sys.argv[4]).items()}
while True:
    j = i % len(imgs)
    args, bufs = frame_request(f"feed:{i}", K, uvs[j], viss[j], imgs[j], None, None, extra)
    while not c.train_frame(**args, **bufs).get("accepted", True):
        time.sleep(0.02)
    i += 1
"""


def prerender(tmp: Path) -> tuple[Path, Path, Path, object]:
    import numpy as np

    sys.path.insert(0, str(REPO / "tests"))
    from _control_common import small_config, write_object

    from keyloc.control.groundtruth import render_frame
    from keyloc.control.randomize import for_mesh, sample_frame
    from keyloc.mesh import load_mesh
    from keyloc.render.renderer import Renderer

    mesh, kp, xyz = write_object(tmp, n_kp=8)
    cfg = small_config(
        width=160, height=120, fx=143.1, fy=143.4, cx=79.8, cy=59.75, distance_range_m=(0.3, 0.5)
    )
    lm = load_mesh(mesh, "m")
    c = for_mesh(cfg, lm.mesh)
    imgs, uvs, viss = [], [], []
    with Renderer(cfg.width, cfg.height) as r:
        for i in range(N_FRAMES):
            g = render_frame(r, sample_frame(c, 0, i), lm.mesh, xyz)
            imgs.append(g.rgb)
            uvs.append(g.instances[0].uv)
            viss.append(g.instances[0].vis)
            K = g.K
    path = tmp / "frames.npz"
    np.savez(path, images=np.stack(imgs), uv=np.stack(uvs), vis=np.stack(viss), K=K)
    return path, mesh, kp, cfg


def _steps_rate(get_step, warm_s: float, window_s: float) -> float:
    """Steps/s over window_s, after the ring is full enough to train and warm_s more."""
    t_end = time.monotonic() + 180
    while get_step() < 3:
        if time.monotonic() > t_end:
            raise RuntimeError("training did not start")
        time.sleep(0.2)
    time.sleep(warm_s)
    s0, t0 = get_step(), time.monotonic()
    time.sleep(window_s)
    return (get_step() - s0) / (time.monotonic() - t0)


def run_socket(frames: Path, warm_s: float, window_s: float) -> float:
    import json

    from clients.services import start
    from protocol.typed import NNClient

    nn = start("nn_server")
    feeder = None
    try:
        feeder = subprocess.Popen(
            [sys.executable, "-c", FEEDER, nn.endpoint, str(frames), str(REPO), json.dumps(NN_CFG)], cwd=REPO
        )
        c = NNClient(nn.endpoint)
        rate = _steps_rate(lambda: c.train_status(timeout_s=15.0)["step"], warm_s, window_s)
        c.close()
        return rate
    finally:
        if feeder is not None:
            feeder.kill()
            feeder.wait()
        nn.stop()


def run_inprocess(frames: Path, warm_s: float, window_s: float) -> float:
    import threading

    import numpy as np
    import torch

    torch.set_num_threads(1)
    from nn_server.online import OnlineTrainer, StreamConfig
    from nn_server.trainer import InputConfig, Sample, TrainConfig, Trainer

    d = np.load(frames)
    k = d["uv"].shape[1]
    t = Trainer(
        {**NN_CFG["model_config"], "num_keypoints": k},
        InputConfig(**NN_CFG["input"]),
        None,
        TrainConfig(**NN_CFG["train"]),
    )
    online = OnlineTrainer(t, StreamConfig(**NN_CFG["stream"]))
    online.start()
    stop = threading.Event()

    def feed() -> None:
        i = 0
        while not stop.is_set():
            j = i % len(d["images"])
            r = online.submit(Sample(d["images"][j].copy(), d["uv"][j], d["vis"][j], frame_id=f"feed:{i}"))
            if r["accepted"]:
                i += 1
            else:
                time.sleep(r["retry_after_ms"] / 1000.0)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        return _steps_rate(lambda: t.step_count, warm_s, window_s)
    finally:
        stop.set()
        th.join()
        online.stop()


def run_inprocess_clean(frames: Path, warm_s: float, window_s: float) -> float:
    """run_inprocess in a fresh process: this one has loaded Mesa (pre-rendering), and importing torch's
    compiler stack into a process with Mesa's LLVM loaded crashes (measured here; that is also why scene
    workers never import torch)."""
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(run_inprocess, (frames, warm_s, window_s))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    warm, window = (2.0, 4.0) if a.quick else (5.0, 20.0)
    rounds = 1 if a.quick else 2
    with tempfile.TemporaryDirectory() as d:
        frames, _mesh, _kp, _cfg = prerender(Path(d))
        pairs = []
        for _ in range(rounds):
            sa = run_socket(frames, warm, window)
            sb = run_inprocess_clean(frames, warm, window)
            pairs.append((sa, sb))
            print(
                f"(a) over ZeroMQ: {sa:.2f} steps/s   (b) in-process: {sb:.2f} steps/s   ratio {sa / sb:.3f}"
            )
        ratio = statistics.median(x / y for x, y in pairs)
    sa = statistics.median(p[0] for p in pairs)
    sb = statistics.median(p[1] for p in pairs)
    note = "hourglass 64 features, 128x128 input, batch 8, 1 torch thread; frames 160x120"
    emit(
        "stream_socket_vs_inprocess",
        sa,
        sb,
        "steps/s",
        ">= 0.95",
        ratio=ratio,
        notes=note,
        baseline_name="same OnlineTrainer in-process",
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
