"""Image -> pose round trip through both services (keyloc's Predictor: PNG over the socket to nn_server predict,
keypoints back, scene_server solve_pnp), for t = 1 and t = 20 MC-dropout passes, broken down by stage.

Baseline, measured in the same run and interleaved round by round: the same work in this process with no
sockets and no PNG (the NN service's own predict handler called directly on the decoded image, then solve_pnp).
The ratio round trip / in-process is the cost of the two services. The goal (issue 9) is < 0.1 s per
prediction with t = 1 for the default model on this CPU; the thesis reports 0.3-0.8 s.

The model is the NN service's single-network default (1-stack hourglass, 64 features, 256x256 full-image input)
with untrained weights (timing does not depend on them), 8 keypoints, on a 640x480 image; then the two-stage
estimator (the demo's default: localiser on 160x120, keypoint net on a 96x96 crop, RANSAC + LM), raw image, against
TwoStage.predict + the same solve_pnp in-process (goals: t = 1 under 50 ms, t = 20 under 150 ms). One thread per
process.

    python bench/predict.py            # 20 rounds at t = 1 (PNG and raw image), 5 at t = 20
    python bench/predict.py --quick    # 3 and 2 rounds (the services' start-up dominates: ~30-50 s here)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from keyloc.render.gl import one_thread_env  # noqa: E402

one_thread_env()

import numpy as np  # noqa: E402
from _common import emit, two_stage_pose_in_process, untrained_two_stage  # noqa: E402


def make_inputs(tmp: Path, n_kp: int = 8):
    """A box mesh, its keypoint file, an untrained default-model checkpoint, a 640x480 PNG and its camera."""
    import cv2
    import torch
    import trimesh

    from keyloc.keypoints import Keypoint, KeypointSet, MeshRef, save_keypoints
    from keyloc.mesh import load_mesh
    from keyloc.pixels import intrinsics
    from nn_server.trainer import Trainer

    torch.set_num_threads(1)
    mesh = trimesh.creation.box(extents=(0.08, 0.05, 0.03))
    mesh.export(tmp / "box.ply")
    lm = load_mesh(tmp / "box.ply", "m")
    xyz = np.asarray(mesh.vertices, float)[:n_kp]
    ks = KeypointSet(
        MeshRef(str(tmp / "box.ply"), lm.sha256, 1.0),
        [Keypoint(f"kp{i:02d}", list(p)) for i, p in enumerate(xyz)],
    )
    save_keypoints(ks, tmp / "kp.json")
    tr = Trainer(
        {"name": "hourglass", "num_keypoints": n_kp}, keypoints_sha256=ks.sha256, keypoint_names=ks.names
    )
    tr.save(tmp / "model.pt")
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (7, 7), 2)
    cv2.imwrite(str(tmp / "image.png"), img)
    K = intrinsics(600.0, 600.0, 319.5, 239.5).tolist()
    (tmp / "cam.json").write_text(json.dumps({"K": K, "width": 640, "height": 480}))
    return tmp / "model.pt", tmp / "kp.json", tmp / "image.png", tmp / "cam.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--rounds-t20", type=int, default=5)
    a = ap.parse_args()
    if a.quick:
        a.rounds, a.rounds_t20 = 3, 2

    import torch

    from clients.cmd_predict import read_image
    from clients.predictor import PredictConfig, Predictor, load_keypoint_set
    from clients.services import services
    from keyloc.camera import load_camera
    from keyloc.convert.pnp import select_keypoints, solve_pnp
    from nn_server import ops as nn_ops

    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="keyloc-bench-predict-"))
    model, kp_path, image_path, cam_path = make_inputs(tmp)
    keypoints = load_keypoint_set(kp_path)
    camera = load_camera(cam_path)
    local = nn_ops.NNOps()  # the in-process baseline's own NN state (no service), closed after its rows
    local.handle_load({"path": str(model)}, {})  # the in-process baseline's model

    def in_process(t: int) -> dict:
        t0 = time.perf_counter()
        image, decode_ms = read_image(image_path)
        t1 = time.perf_counter()
        res, _ = local.handle_predict({"t": t}, {"image": image})
        t2 = time.perf_counter()
        uv = np.array([k["uv"] for k in res["keypoints"]])
        cov = np.array([k["cov"] for k in res["keypoints"]])
        score = np.array([k["score"] for k in res["keypoints"]])
        used = select_keypoints(uv, score, 0.0, (camera.width, camera.height))
        solve_pnp(keypoints.xyz[used], uv[used], camera.K, cov=cov[used])
        t3 = time.perf_counter()
        return {"decode": decode_ms, "nn": 1e3 * (t2 - t1), "pnp": 1e3 * (t3 - t2), "total": 1e3 * (t3 - t0)}

    try:
        rows = {}
        keys = ("decode", "nn", "nn_service", "pnp", "total")
        with services() as (scene_ep, nn_ep):
            for t, rounds, enc in ((1, a.rounds, "png"), (1, a.rounds, "raw"), (20, a.rounds_t20, "png")):
                cfg = PredictConfig(mc=t, min_score=0.0, encoding=enc)
                with Predictor(scene_ep, nn_ep, model, keypoints, cfg) as pred:
                    pred.predict(read_image(image_path)[0], camera)  # warm-up (first call allocates)
                    in_process(t)
                    svc, base = [], []
                    for _ in range(rounds):
                        image, decode_ms = read_image(image_path)
                        r = pred.predict(image, camera, decode_ms=decode_ms)
                        svc.append({**r["timing_ms"], "nn_service": r["nn_timing_ms"]["total"]})
                        base.append(in_process(t))
                med = {k: statistics.median(r[k] for r in svc) for k in keys}
                medb = {k: statistics.median(r[k] for r in base) for k in ("decode", "nn", "pnp", "total")}
                rows[(t, enc)] = (med, medb)
                print(
                    f"t={t:2d} {enc}: round trip total {med['total']:.1f} ms (decode {med['decode']:.1f}, nn {med['nn']:.1f} "
                    f"of which inside nn_server {med['nn_service']:.1f}, pnp {med['pnp']:.1f}); in-process total "
                    f"{medb['total']:.1f} ms (nn {medb['nn']:.1f}, pnp {medb['pnp']:.1f}) [{rounds} rounds]",
                    flush=True,
                )
    finally:
        local.close()
    two = two_stage_rows(tmp, a.rounds, a.rounds_t20, a.quick)
    load = os.getloadavg()[0]
    for (t, enc), (med, medb) in rows.items():
        emit(
            f"predict round trip, t={t}, image as {enc} (default hourglass, 640x480, 8 keypoints)",
            med["total"] / 1e3,
            medb["total"] / 1e3,
            "s",
            "< 0.1 s at t = 1 (thesis: 0.3-0.8 s)" if t == 1 else "stage breakdown",
            notes=f"decode {med['decode']:.1f} / nn {med['nn']:.1f} (in nn_server {med['nn_service']:.1f}) / "
            f"pnp {med['pnp']:.1f} ms; load average {load:.1f}; ratio = round trip / in-process",
            baseline_name="same work in-process, no sockets",
        )

    for t, med, medb in two:
        emit(
            f"predict round trip, two-stage estimator, t={t} (default localiser + 96 px crop net, 640x480, "
            "8 keypoints, through both services)",
            med["total"] / 1e3,
            medb["total"] / 1e3,
            "s",
            "< 0.05 s at t = 1" if t == 1 else "< 0.15 s at t = 20",
            notes=f"decode {med['decode']:.1f} / nn {med['nn']:.1f} (in nn_server {med['nn_service']:.1f}) / "
            f"pnp {med['pnp']:.1f} ms; load average {load:.1f}; ratio = round trip / in-process "
            "(TwoStage.predict + the same RANSAC + LM solve_pnp)",
            baseline_name="same work in-process, no sockets",
        )


def two_stage_rows(tmp: Path, rounds: int, rounds_t20: int, quick: bool) -> list[tuple[int, dict, dict]]:
    """The two-stage estimator (untrained, min_score 0 so the keypoint stage always runs) through both services
    with the image sent raw, interleaved round by round with the same work in this process."""
    from clients.predictor import PredictConfig, Predictor
    from clients.services import services

    model, keypoints, image, camera = untrained_two_stage()
    path = model.save(tmp / "two_stage.pt")

    def in_process(t: int) -> dict:
        nn_s, pnp_s = two_stage_pose_in_process(model, keypoints, image, camera, t)
        return {"decode": 0.0, "nn": 1e3 * nn_s, "pnp": 1e3 * pnp_s, "total": 1e3 * (nn_s + pnp_s)}

    out = []
    keys = ("decode", "nn", "nn_service", "pnp", "total")
    with services() as (scene_ep, nn_ep):
        for t, n in ((1, rounds), (20, rounds_t20)) if not quick else ((1, rounds),):
            with Predictor(scene_ep, nn_ep, path, keypoints, PredictConfig(mc=t, min_score=0.0)) as pred:
                pred.predict(image, camera)  # warm-up
                in_process(t)
                svc, base = [], []
                for _ in range(n):
                    r = pred.predict(image, camera)
                    svc.append({**r["timing_ms"], "nn_service": r["nn_timing_ms"]["total"]})
                    base.append(in_process(t))
            med = {k: statistics.median(r[k] for r in svc) for k in keys}
            medb = {k: statistics.median(r[k] for r in base) for k in ("decode", "nn", "pnp", "total")}
            print(
                f"two-stage t={t:2d}: round trip total {med['total']:.1f} ms (nn {med['nn']:.1f}, inside nn_server "
                f"{med['nn_service']:.1f}, pnp {med['pnp']:.1f}); in-process {medb['total']:.1f} ms [{n} rounds]",
                flush=True,
            )
            out.append((t, med, medb))
    return out


if __name__ == "__main__":
    main()
