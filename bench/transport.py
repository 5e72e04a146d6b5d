"""Transport: round trips/s and GB/s through keyloc's protocol layer against bare pyzmq REQ/REP, same bytes.

The message has 3 parts: a JSON header, a 640x480x3 uint8 image and a [12, 2] float64 keypoint array. keyloc's
side is a real scene_server process answering `echo` (hashing switched off, so that both sides do the same work:
receive, answer with the same buffers); its client encodes with protocol.envelope and decodes and validates the
reply. The baseline is a bare REP process that returns the frames it got, driven by a bare REQ client.

Which cores the processes land on moves this figure by up to 6x on the 2-core machines here, so both servers and
both clients are pinned the same way (server on the last core, client on the first), and the two are interleaved
A B A B; the figure is the median of the per-pair ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np
import zmq
from _common import REPO, emit, median_ratio

from protocol.typed import SceneClient

BARE_SERVER = r"""
import os, sys, zmq
os.sched_setaffinity(0, {int(sys.argv[2])})
ctx = zmq.Context()
s = ctx.socket(zmq.REP)
port = s.bind_to_random_port("tcp://127.0.0.1")
print(port, flush=True)
while True:
    frames = s.recv_multipart(copy=False)
    if len(frames) == 1 and frames[0].bytes == b"stop":
        s.send(b"bye"); break
    s.send_multipart(frames, copy=False)
"""


def _cores() -> tuple[int, int]:
    cores = sorted(os.sched_getaffinity(0))
    return cores[0], cores[-1]


def _start_keyloc(core: int) -> tuple[subprocess.Popen, str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.Popen(
        [
            "taskset",
            "-c",
            str(core),
            sys.executable,
            "-m",
            "scene_server",
            "--bind",
            "tcp://127.0.0.1:0",
            "--log-level",
            "WARNING",
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=env,
    )
    while True:
        line = p.stdout.readline()
        if line.startswith("KEYLOC_READY "):
            return p, json.loads(line[13:])["endpoint"]
        if not line and p.poll() is not None:
            raise RuntimeError("scene_server did not start")


def _start_bare(core: int) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen(
        [sys.executable, "-c", BARE_SERVER, "x", str(core)], stdout=subprocess.PIPE, text=True
    )
    return p, f"tcp://127.0.0.1:{int(p.stdout.readline())}"


def run_keyloc(client: SceneClient, image: np.ndarray, kp: np.ndarray, seconds: float) -> float:
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        # the same frames as bare_frames below (header args {"hash": false}, then image, keypoints), new id aside
        _, bufs = client.echo({"image": image, "keypoints": kp}, hash=False)
        assert bufs["image"].shape == image.shape
        n += 1
    return n / (time.perf_counter() - t0)


def run_bare(sock: zmq.Socket, frames: list, seconds: float) -> float:
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        sock.send_multipart(frames, copy=False)
        back = sock.recv_multipart(copy=False)
        assert len(back) == 3
        n += 1
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="a few seconds, for the test suite")
    ap.add_argument("--pairs", type=int, default=9)
    ap.add_argument("--seconds", type=float, default=1.0, help="per measurement")
    a = ap.parse_args()
    pairs, seconds = (3, 0.2) if a.quick else (max(7, a.pairs), a.seconds)

    client_core, server_core = _cores()
    os.sched_setaffinity(0, {client_core})
    image = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    kp = np.random.default_rng(1).uniform(0, 640, (12, 2))
    from protocol import envelope as E

    bare_frames = [
        bytes(f) for f in E.encode_request("echo", "bare", {"hash": False}, {"image": image, "keypoints": kp})
    ]
    nbytes = sum(len(f) for f in bare_frames)

    kp_proc, kp_ep = _start_keyloc(server_core)
    bare_proc, bare_ep = _start_bare(server_core)
    client = SceneClient(kp_ep)
    sock = zmq.Context.instance().socket(zmq.REQ)
    sock.connect(bare_ep)
    try:
        run_keyloc(client, image, kp, 0.2)  # warm-up
        run_bare(sock, bare_frames, 0.2)
        results = []
        for _ in range(pairs):
            results.append((run_keyloc(client, image, kp, seconds), run_bare(sock, bare_frames, seconds)))
    finally:
        sock.send(b"stop")
        sock.recv()
        sock.close(0)
        client.close()
        kp_proc.terminate()
        kp_proc.wait()
        bare_proc.wait()
    ratio = median_ratio(results)
    k = float(np.median([r[0] for r in results]))
    b = float(np.median([r[1] for r in results]))
    for i, (x, y) in enumerate(results):
        print(f"pair {i}: keyloc {x:8.1f} rt/s   bare {y:8.1f} rt/s   ratio {x / y:.3f}")
    gbs = 2 * nbytes * k / 1e9
    print(
        f"keyloc {k:.1f} round trips/s ({gbs:.2f} GB/s both ways), bare {b:.1f}; median pair ratio {ratio:.3f}"
    )
    emit(
        "transport (echo, 3 parts, 921 KB)",
        k,
        b,
        "round trips/s",
        ">= 0.9",
        ratio=ratio,
        notes=f"{gbs:.2f} GB/s; {pairs} interleaved pairs; median of pair ratios",
        baseline_name="bare pyzmq REQ/REP",
    )


if __name__ == "__main__":
    main()
