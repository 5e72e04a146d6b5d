"""keyloc track --model m.pt (--video FILE | --images DIR) [--camera cam.json] [--keypoints kp.json] --out DIR

Follows the object through a video or an image sequence (docs/guide/track.md): per frame the previous filtered
pose gives the crop (the localiser runs only to start and to recover) and, for a prior-knowledge model, the
prior channels (the keypoints projected at the predicted pose); the NN service predicts keypoints with
covariances, the scene service solves PnP with its 6x6 covariance, and a constant-velocity Kalman filter on
the pose (keyloc/track/filter.py) fuses them, gated by the pose confidence (a frame that fails it is a
prediction only). After --search-after frames (3) without a measurement the localiser searches the image again
while the track coasts on its prediction; after --lost-after frames (15) the track is dropped.

--images DIR: a folder of images in name order, a BOP scene folder (scene_camera.json, rgb/: its cam_K is
the camera, and its scene_gt.json the ground truth), or a rendered sequence (`keyloc sequence`: its scene,
keypoint set and fps). --fps defaults to the video's, the sequence's, else 30.

Writes to --out: track.json (per-frame poses with their 6x6 covariances, the measurements, statuses), track.csv
(one row a frame, docs/guide/track.md), contact_sheet.png (overlays of every n-th frame), with --video-out an
overlay video, and with ground truth track.png (errors and standard deviations over time) and metrics in
track.json's "summary".
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from clients import args as cli


def add_parser(subparsers) -> None:
    p = cli.add_command(subparsers, "track", "follow an object through a video with a filtered pose", __doc__)
    p.add_argument("--model", required=True, help="checkpoint (keyloc.ckpt) of a two-stage model")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--video", default=None, help="video file (anything OpenCV reads)")
    src.add_argument("--images", default=None, help="folder of images, a BOP scene, or a rendered sequence")
    p.add_argument("--camera", default=None, help="camera file (not needed for a BOP scene)")
    p.add_argument("--keypoints", default=None, help="keypoint-set file (default: a rendered sequence's)")
    cli.add_out(p, "output folder")
    cli.add_mc(p)
    p.add_argument(
        "--fps", type=float, default=None, help="frame rate (default: the video's/sequence's, else 30)"
    )
    p.add_argument(
        "--lost-after", type=int, default=15, help="frames without a measurement before the track is dropped"
    )
    p.add_argument(
        "--search-after",
        type=int,
        default=3,
        help="frames without a measurement before the localiser searches",
    )
    p.add_argument(
        "--no-confidence-gate", action="store_true", help="accept measurements whatever their confidence"
    )
    p.add_argument("--cov-scale", type=float, default=1.0, help="factor on each measured cov6")
    p.add_argument("--q-rot", type=float, default=None, help="rotational acceleration noise density, rad²/s³")
    p.add_argument(
        "--q-trans", type=float, default=None, help="translational acceleration noise density, m²/s³"
    )
    p.add_argument("--max-frames", type=int, default=None, help="track only the first N frames")
    p.add_argument(
        "--sheet-every", type=int, default=None, help="contact sheet: every n-th frame (default 20)"
    )
    p.add_argument("--video-out", default=None, help="also write an overlay video (.mp4 or .avi) here")
    cli.add_endpoints(p)
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------- inputs


def _sequence_source(images: Path):
    """(scene folder or None, dataset root or None, split) of --images."""
    if (images / "scene_camera.json").exists():
        return images, images.parent.parent, images.parent.name
    man = images / "manifest.json"
    if man.exists():
        split = json.loads(man.read_text()).get("split", "test")
        scenes = sorted(p for p in (images / split).iterdir() if p.is_dir() and p.name.isdigit())
        if scenes:
            return scenes[0], images, split
    return None, None, None


def read_frames(args):
    """(frame iterator of RGB images, camera, keypoints path, fps, gt list or None, visib list or None)."""
    import cv2

    from keyloc.camera import Camera, load_camera

    if args.video:
        cap = cv2.VideoCapture(args.video)
        if not cap.isOpened():
            raise ValueError(f"--video {args.video}: OpenCV cannot open it")
        fps = args.fps or (cap.get(cv2.CAP_PROP_FPS) or 30.0)

        def frames():
            while True:
                ok, bgr = cap.read()
                if not ok:
                    cap.release()
                    return
                yield bgr[:, :, ::-1].copy()

        if args.camera is None:
            raise ValueError("--camera is required with --video")
        return frames(), load_camera(args.camera), args.keypoints, fps, None, None
    images = Path(args.images)
    if not images.is_dir():
        raise ValueError(f"--images {images}: no such folder")
    scene, root, split = _sequence_source(images)
    kp = args.keypoints
    gts = visib = None
    if scene is not None:
        from keyloc.formats.bop_reader import Dataset
        from keyloc.track.sequence import read_sequence_fps

        ds = Dataset(root, split)
        sid = int(scene.name)
        ids = sorted(i for s, i in ds.frames() if s == sid)
        frs = [ds.frame(sid, i) for i in ids]
        if kp is None and ds.keypoints_path(1) is not None:
            kp = str(ds.keypoints_path(1))
        fps = args.fps or read_sequence_fps(root)
        first = cv2.imread(str(frs[0].rgb_path))
        h, w = first.shape[:2]
        camera = load_camera(args.camera) if args.camera else Camera(K=frs[0].K.tolist(), width=w, height=h)
        if frs[0].instances:
            gts = [(f.instances[0].R, f.instances[0].t) if f.instances else None for f in frs]
            visib = [f.instances[0].visib_fract if f.instances else None for f in frs]
        paths = [f.rgb_path for f in frs]
    else:
        suffixes = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
        paths = sorted(p for p in images.iterdir() if p.suffix.lower() in suffixes)
        if not paths:
            raise ValueError(f"--images {images}: no images")
        if args.camera is None:
            raise ValueError("--camera is required for a folder of images")
        camera = load_camera(args.camera)
        fps = args.fps or 30.0

    def frames():
        for p in paths:
            bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"{p}: not a readable image")
            yield bgr[:, :, ::-1].copy()

    if kp is None:
        raise ValueError("--keypoints is required (the keypoint set the model was trained on)")
    return frames(), camera, kp, fps, gts, visib


# ---------------------------------------------------------------------------------------------- the loop


def track_frames(predictor, frames, camera, config, max_frames=None, on_frame=None) -> list:
    """TrackFrames of the frames through the Predictor's services (keyloc/track/tracker.py)."""
    import numpy as np

    from keyloc.camera import project, undistort_image
    from keyloc.track.tracker import Tracker

    if not predictor.two_stage:
        raise ValueError("keyloc track needs a two-stage model (its crop follows the pose)")
    K = np.asarray(camera.K, np.float64)
    uses_priors = bool(((predictor.model_info or {}).get("model") or {}).get("uses_priors"))
    tracker = Tracker(
        predictor.keypoints.xyz,
        K,
        (camera.width, camera.height),
        predictor.estimate_config(),
        predictor.hull,
        config,
    )
    solve = lambda uv, cov, used, s: predictor.solve(uv, cov, K, used, s)  # noqa: E731
    out = []
    for i, image in enumerate(frames):
        if max_frames is not None and i >= max_frames:
            break
        if image.shape[:2] != (camera.height, camera.width):
            raise ValueError(
                f"frame {i} is {image.shape[1]}x{image.shape[0]}, the camera {camera.width}x{camera.height}"
            )
        if camera.has_distortion:
            image = undistort_image(image, camera)
        prior_uv = prior_valid = None
        pose = tracker.predicted() if uses_priors else None
        if pose is not None:  # the prior channels: the keypoints projected at the predicted pose
            prior_uv, z = project(predictor.keypoints.xyz, K, pose[0], pose[1])
            prior_valid = np.isfinite(prior_uv).all(axis=1) & (z > 0)
            prior_uv = np.where(prior_valid[:, None], prior_uv, 0.0)
        fr = tracker.step(predictor.keypoint_prediction(image, prior_uv, prior_valid), solve)
        out.append(fr)
        if on_frame is not None:
            on_frame(i, image, fr)
    return out


def summary(records: list[dict], gts, visib, pts, diameter: float) -> dict:
    """The GT metrics of a track (keyloc/track/metrics.py)."""
    import numpy as np

    from keyloc.track import metrics as M

    n = len(records)
    gts = gts[:n]
    visib = visib[:n] if visib else [1.0] * n
    poses = [None if r["R"] is None else (np.asarray(r["R"]), np.asarray(r["t"])) for r in records]
    nees = [
        M.frame_errors(p[0], p[1], r["cov6"], g, pts)["nees"]
        for p, r, g in zip(poses, records, gts, strict=True)
        if p is not None
    ]
    pairs = M.static_pairs(gts)
    return {
        "frames": n,
        "add_recall": M.add_recall(poses, gts, pts, diameter),
        "nees_mean": float(np.mean(nees)) if nees else None,
        "nees_median": float(np.median(nees)) if nees else None,
        "jitter_static_m": M.jitter(poses, pairs, pts),
        "static_pairs": len(pairs),
        "recovery_frames": M.recovery_frames(records, gts, visib, pts, diameter),
        "statuses": {
            s: sum(r["status"] == s for r in records) for s in ("init", "updated", "predicted", "lost")
        },
    }


def write_plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    def col(k):
        return np.array([float(r[k]) if r[k] != "" else np.nan for r in rows])

    f = col("frame")
    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    re, sdr = col("re_deg"), np.degrees(np.sqrt(col("sd_rx") ** 2 + col("sd_ry") ** 2 + col("sd_rz") ** 2))
    te, sdt = 1e3 * col("te_m"), 1e3 * np.sqrt(col("sd_tx") ** 2 + col("sd_ty") ** 2 + col("sd_tz") ** 2)
    ax[0].plot(f, re, label="rotation error (deg)")
    ax[0].plot(f, sdr, "--", label="filter σ, ‖diag‖ (deg)")
    ax[1].plot(f, te, label="translation error (mm)")
    ax[1].plot(f, sdt, "--", label="filter σ, ‖diag‖ (mm)")
    ax[2].semilogy(f, col("nees"), ".", ms=3, label="NEES")
    ax[2].axhline(6.0, color="k", lw=0.8, label="6 (dof)")
    vis = col("visib_fract")
    for a in ax:
        a.legend(loc="upper right", fontsize=8)
        a.grid(alpha=0.3)
        for i in np.flatnonzero(vis <= 0):
            a.axvspan(i - 0.5, i + 0.5, color="0.85", lw=0)
    ax[2].set_xlabel("frame (grey: object hidden)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run(args) -> int:
    import numpy as np

    from clients.cmd_predict import load_mesh_for_overlay
    from clients.overlay import contact_sheet, draw_pose_overlay
    from clients.predictor import PredictConfig, Predictor, load_keypoint_set
    from keyloc.track import metrics as M
    from keyloc.track.filter import FilterConfig
    from keyloc.track.tracker import TrackConfig

    from .services import services

    try:
        frames, camera, kp_path, fps, gts, visib = read_frames(args)
        keypoints = load_keypoint_set(kp_path)
        fkw = {k: v for k, v in (("q_rot", args.q_rot), ("q_trans", args.q_trans)) if v is not None}
        config = TrackConfig(
            fps=float(fps),
            lost_after=args.lost_after,
            search_after=args.search_after,
            use_confidence=not args.no_confidence_gate,
            filter=FilterConfig(cov_scale=args.cov_scale, **fkw),
        )
    except (ValueError, OSError, KeyError) as e:
        print(f"keyloc track: {e}", file=sys.stderr)
        return 1
    if args.nn is None and not Path(args.model).is_file():
        print(f"keyloc track: --model {args.model}: no such checkpoint file", file=sys.stderr)
        return 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mesh = load_mesh_for_overlay(keypoints)
    overlays: list = []
    every = max(1, args.sheet_every or 20)
    writer = [None]

    def on_frame(i, image, fr):
        if i % every and not args.video_out:
            return  # overlays cost ~20 ms a frame: only the contact sheet's (and the video's) are drawn
        title = f"{i} {fr.status}" + (
            "" if fr.R is None else f"  sd_t {1e3 * np.sqrt(np.trace(fr.cov6[3:, 3:])):.1f} mm"
        )
        img = draw_pose_overlay(image, camera.K, fr.R, fr.t, mesh=mesh,
                                gt_pose=gts[i] if gts else None, title=title)  # fmt: skip
        if i % every == 0:
            overlays.append((i, img[::2, ::2].copy()))
        if args.video_out:
            import cv2

            if writer[0] is None:
                fourcc = cv2.VideoWriter_fourcc(*("mp4v" if args.video_out.endswith(".mp4") else "MJPG"))
                writer[0] = cv2.VideoWriter(args.video_out, fourcc, float(fps), (img.shape[1], img.shape[0]))
            writer[0].write(img[:, :, ::-1])

    with (
        services(args.scene, args.nn) as (scene_ep, nn_ep),
        Predictor(scene_ep, nn_ep, args.model, keypoints, PredictConfig(mc=args.mc)) as predictor,
    ):
        # timed: the tracking loop (reading, tracking, overlays), not the services' start
        t0 = time.perf_counter()
        try:
            track = track_frames(predictor, frames, camera, config, args.max_frames, on_frame)
        except ValueError as e:
            print(f"keyloc track: {e}", file=sys.stderr)
            return 1
        elapsed = time.perf_counter() - t0
    if writer[0] is not None:
        writer[0].release()
    records = [fr.to_json() for fr in track]
    pts = np.asarray(mesh[0]) if mesh is not None else keypoints.xyz
    from keyloc.score.pose_error import model_diameter

    diameter = model_diameter(pts)
    rows = [
        M.csv_row(r, gts[i] if gts else None, visib[i] if visib else None, pts) for i, r in enumerate(records)
    ]
    M.write_csv(out / "track.csv", rows)
    result = {"format": "keyloc.track", "version": 1, "fps": fps, "frames": records, "seconds": elapsed,
              "frames_per_s": len(records) / elapsed if elapsed > 0 else None, "model": str(args.model)}  # fmt: skip
    if gts:
        result["summary"] = summary(records, gts, visib, pts, diameter)
        write_plot(out / "track.png", rows)
    (out / "track.json").write_text(json.dumps(result, indent=1))
    if overlays:
        import cv2

        sheet = contact_sheet([im for _, im in overlays], cols=4, labels=[str(i) for i, _ in overlays])
        cv2.imwrite(str(out / "contact_sheet.png"), sheet[:, :, ::-1])
    s = result.get("summary") or {}
    line = f"track: {len(records)} frames in {elapsed:.1f} s ({result['frames_per_s']:.1f} frames/s)"
    if s:
        line += f", ADD<0.1d {s['add_recall']:.3f}"
        if s["nees_mean"] is not None:
            line += f", mean NEES {s['nees_mean']:.2f}"
    print(line + f"; wrote {out}")
    return 0
