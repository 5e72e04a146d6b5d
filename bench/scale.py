"""Scale-out: frames/s that 2 scene services deliver to one NN service, against 1, in the same run (goal >= 1.6).

The NN service holds a two-stage model and a stream open as a sink (train_start with stages []: every view is
received, recorded in the lease table and kept in the ring, nothing trains), so the figure is what the renderers
and the protocol deliver. Each measurement opens a fresh stream, tells 1 or 2 scene services to feed it, waits
for the first frames, then counts the distinct indices received over a window. 1 and 2 alternate (A B A B); the
figure is the median of the per-pair ratios. On a 2-core machine two renderers plus the NN service's socket
thread share the cores, so the ratio reaches 2 only with the machine otherwise idle: the load average is in the
notes.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from _common import emit

from keyloc.render.gl import one_thread_env

one_thread_env()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    pairs_n, warm_s, window_s = (1, 2.5, 2.0) if a.quick else (5, 4.0, 12.0)
    from clients.services import start
    from clients.stream import two_stage_config
    from keyloc.assets import default_object_path
    from keyloc.control.randomize import RandomizationConfig, for_mesh
    from keyloc.keypoints import Keypoint, KeypointSet, MeshRef
    from keyloc.mesh import load_mesh
    from protocol.typed import NNClient, SceneClient

    lm = load_mesh(default_object_path(), "m")
    kp = lm.mesh.vertices[::14]
    ks = KeypointSet(MeshRef(lm.path, lm.sha256, lm.scale_to_m),
                     [Keypoint(f"kp{j}", [float(x) for x in p], None, "manual") for j, p in enumerate(kp)])  # fmt: skip
    kp_json = json.loads(json.dumps(ks.to_json()))
    cfg = for_mesh(RandomizationConfig(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5,
                                       distance_range_m=(0.25, 0.4), rotation_mode="upright"), lm.mesh)  # fmt: skip
    job = {"kind": "view", "mesh": {"path": str(default_object_path()), "sha256": lm.sha256, "units": "m"},
           "keypoints": kp_json, "keypoints_sha256": ks.sha256, "config": cfg.to_json(), "seed": 0}  # fmt: skip
    nn = start("nn_server")
    scenes = [start("scene_server"), start("scene_server")]
    load0 = os.getloadavg()[0]
    try:
        c = NNClient(nn.endpoint)
        c.load(config=two_stage_config(kp_json, lm), timeout_s=120)
        feeders = [SceneClient(s.endpoint) for s in scenes]

        def rate(k: int) -> float:
            c.train_start(source="stream", job=job, stages=[], minutes=60.0, ring_capacity=256, min_fill=1,
                          timeout_s=60, wait_busy_s=30)  # fmt: skip
            for f in feeders[:k]:
                f.feed(action="start", nn=nn.endpoint)
            time.sleep(warm_s)
            n0 = c.train_status()["stream"]["received"]
            t0 = time.monotonic()
            time.sleep(window_s)
            n1 = c.train_status()["stream"]["received"]
            r = (n1 - n0) / (time.monotonic() - t0)
            for f in feeders[:k]:
                f.feed(action="stop")
            c.train_stop()
            time.sleep(0.5)
            return r

        pairs = []
        for _ in range(pairs_n):
            two, one = rate(2), rate(1)
            pairs.append((two, one))
            print(f"2 scene services: {two:.1f} views/s, 1: {one:.1f} views/s, ratio {two / one:.2f}")
        for f in feeders:
            f.close()
        c.close()
    finally:
        for s in scenes:
            s.stop()
        nn.stop()
    emit(
        "scale-out: 2 scene services vs 1 feeding one NN service (a sink that does not train)",
        round(statistics.median(p[0] for p in pairs), 1),
        round(statistics.median(p[1] for p in pairs), 1),
        "views/s",
        ">= 1.6",
        round(statistics.median(p[0] / p[1] for p in pairs), 3),
        f"demo object, 640x480 frames, pool views; {len(pairs)} pairs; load average at start {load0:.2f}",
        "1 scene service",
    )


if __name__ == "__main__":
    main()
