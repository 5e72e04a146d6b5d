"""keyloc predict --model m.pt --image IMG --camera cam.json --keypoints kp.json --out result.json
               [--prior FILE] [--mc T] [--pnp METHOD] [--overlay PNG] [--json]

The image goes to the NN service (keypoints with covariances come back), the scene service solves PnP with the
3D keypoints and K, and the result (docs/formats.md "predict result": keypoints, pose with cov6, timing_ms) is
written to --out.

Batch: --image may be a folder; every .png/.jpg/.jpeg in it is predicted, --out is then a folder of
<stem>.json (and --overlay a folder of <stem>.png), and a last line says "predict: N of M images with a pose,
V valid". A BOP scene folder (scene_camera.json and rgb/) works too: each image uses its own cam_K and --camera
is not needed.

Checked before any service starts: the --model file (unless --nn names a running service), --mc (1-256), and
each image's size against the camera's. A keypoint file that is not the set the model was trained on is refused
naming the file and both sha256 hashes.

--pnp takes "[ransac+]METHOD[+lm|+weighted]", METHOD one of epnp_iterative (default, DREAM: EPnP then
ITERATIVE), iterative, epnp, sqpnp, p3p, ap3p, ippe, dls, upnp (dls and upnp run EPnP: OpenCV 5 removed them).

--runtime onnx runs the two-stage estimator locally with onnxruntime on a `keyloc export` folder (--model DIR;
no services, no torch; docs/formats.md "ONNX export"); the result has the same schema. Unless --pnp, --ransac-px
or --min-score are given, its PnP is the two-stage one (ransac+epnp_iterative+lm at 5 px, min score 0).

Exit status: 0 with a pose, 2 when no pose was found (too few usable keypoints or a failed solve), 1 on errors.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from pathlib import Path

from clients import args as cli

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
# --pnp, --ransac-px and --min-score default to the model's own (None here): a two-stage model's is
# pipeline.TWO_STAGE_PNP at 5 px with min score 0, a single network's epnp_iterative at 8 px with min score 0.1.


def add_parser(subparsers) -> None:
    summary = "image -> keypoints with covariances -> PnP pose with a 6x6 covariance"
    p = cli.add_command(subparsers, "predict", summary, __doc__)
    p.add_argument(
        "--model", required=True, help="checkpoint (keyloc.ckpt); with --runtime onnx an export folder"
    )
    p.add_argument(
        "--runtime",
        choices=("service", "onnx"),
        default="service",
        help="service: the NN and scene services (default); onnx: onnxruntime in this process (two-stage models "
        "exported by keyloc export)",
    )
    p.add_argument("--image", required=True, help="image file, or a folder of images (batch)")
    p.add_argument(
        "--camera",
        default=None,
        help="camera file (keyloc JSON, BOP, ROS YAML, OpenCV XML/YAML); not needed for a BOP scene folder",
    )
    p.add_argument("--keypoints", required=True, help="keypoint-set file the model was trained on")
    cli.add_out(p, "result JSON (a folder in batch mode)")
    p.add_argument("--prior", default=None, help="prior file: {type: pose|uv|joints, ...} (docs/formats.md)")
    cli.add_mc(p)
    p.add_argument(
        "--pnp",
        default=None,
        help="[ransac+]METHOD[+lm|+weighted] (default: the model's: ransac+epnp_iterative+lm for two-stage "
        "models, epnp_iterative for a single network)",
    )
    p.add_argument(
        "--ransac-px",
        type=float,
        default=None,
        help="RANSAC inlier threshold in px (default 5 two-stage, else 8)",
    )
    p.add_argument(
        "--min-score",
        type=float,
        default=None,
        help="drop keypoints scoring below this (default 0 two-stage: RANSAC decides; else 0.1)",
    )
    cli.add_refine(p)
    p.add_argument(
        "--cov-method", default=None, help="NN covariance method (moments, moments_paper, explicit, ...)"
    )
    p.add_argument("--overlay", default=None, help="write the overlay PNG here (a folder in batch mode)")
    p.add_argument("--sigma", type=float, default=2.0, help="uncertainty ellipses at this Mahalanobis radius")
    p.add_argument(
        "--image-encoding",
        choices=("raw", "png", "jpeg"),
        default="raw",
        help="how the image travels to the NN service (raw: fastest on loopback; png: lossless, smaller)",
    )
    p.add_argument(
        "--max-instances",
        type=int,
        default=0,
        help="find up to N instances of the object (two-stage models): the result is then {instances: [one "
        "predict result each], n_instances}; 0 (default): the best one, as a single result",
    )
    p.add_argument("--json", action="store_true", help="print the result JSON on stdout")
    cli.add_endpoints(p)
    p.set_defaults(func=run)


def read_image(path: Path):
    """uint8 HxWx3 RGB and the decode time in ms."""
    import cv2
    import numpy as np

    t0 = time.perf_counter()
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: not a readable image")
    rgb = np.ascontiguousarray(bgr[:, :, ::-1])
    return rgb, 1e3 * (time.perf_counter() - t0)


def load_mesh_for_overlay(keypoints):
    """(vertices m, faces) of the keypoint set's mesh, or None when the file is not there."""
    if keypoints.mesh_path is None or not Path(keypoints.mesh_path).exists():
        return None
    from keyloc.mesh import load_mesh, units_of_scale

    units = units_of_scale(keypoints.scale_to_m) or "m"
    m = load_mesh(keypoints.mesh_path, units=units).mesh
    return m.vertices, m.faces


def write_overlay(path: Path, image, result: dict, camera, mesh, sigma: float) -> None:
    import cv2

    from keyloc.camera import undistort_image

    results = result["instances"] if "instances" in result else [result]
    if results and results[0].get("image_frame") == "undistorted":
        image = undistort_image(image, camera)
    for r in results:  # each instance drawn over the others
        image = _draw_result(image, r, camera, mesh, sigma)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image[:, :, ::-1])


def _draw_result(image, result: dict, camera, mesh, sigma: float):
    import numpy as np

    from clients.overlay import draw_pose_overlay

    kps = result["keypoints"]
    uv = np.array([k["uv"] for k in kps], np.float64).reshape(-1, 2)
    cov = np.array([k["cov"] for k in kps], np.float64).reshape(-1, 2, 2)
    pose = result["pose"]
    R = np.asarray(pose["R"]) if pose.get("success") else None
    t = np.asarray(pose["t"]) if pose.get("success") else None
    if pose.get("success"):
        title = (
            f"{pose['method']}  reproj {pose['reproj_err_px']:.2f} px  {len(pose['inliers'])}/{len(kps)} kp"
        )
    else:
        title = "no pose: " + "; ".join(pose.get("notes") or ["PnP failed"])
    if "instance" in result:
        title = f"#{result['instance']} {title}"
    return draw_pose_overlay(image, camera.K, R, t, mesh=mesh, uv=uv, cov=cov, sigma=sigma, title=title)


def _images(path: Path) -> list[Path]:
    if path.is_dir():
        if (path / "scene_camera.json").exists():
            path = next((path / d for d in ("rgb", "gray") if (path / d).is_dir()), path)
        return sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    return [path]


def _bop_cameras(scene: Path):
    """{image stem: Camera} from a BOP scene's scene_camera.json (image size read from each image)."""
    import cv2

    from keyloc.camera import Camera

    cams = json.loads((scene / "scene_camera.json").read_text())
    out = {}
    for img in _images(scene):
        entry = cams.get(str(int(img.stem))) if img.stem.isdigit() else None
        if entry is None:
            continue
        h, w = cv2.imread(str(img), cv2.IMREAD_UNCHANGED).shape[:2]
        out[img.stem] = Camera(
            K=[entry["cam_K"][0:3], entry["cam_K"][3:6], entry["cam_K"][6:9]], width=w, height=h
        )
    return out


MC_RANGE = (1, 256)  # the t the NN service (and the ONNX runtime) accept


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file as cv2.imread will decode it (EXIF orientation applied), read from its
    header. ValueError when it is not a readable image."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            w, h = im.size
            orientation = im.getexif().get(0x0112, 1)  # 5-8: rotated by 90 degrees, cv2.imread turns it
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
        rgb, _ = read_image(path)  # a file PIL cannot open may still be one OpenCV reads
        return rgb.shape[1], rgb.shape[0]
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


def check_inputs(args, images: list[Path], camera, bop_scene: bool) -> None:
    """What predict can check before any service starts (ValueError with the one line to print): the --model
    file, --mc, and every image's size against the camera's."""
    model = Path(args.model)
    if args.runtime == "onnx":
        if not model.exists():  # (what is there, the export's reader checks)
            raise ValueError(f"--model {model}: no such export folder (make one with keyloc export)")
    elif args.nn is None and not model.is_file():  # (a running --nn service may see other files)
        raise ValueError(f"--model {model}: no such checkpoint file")
    if args.mc is not None and not MC_RANGE[0] <= args.mc <= MC_RANGE[1]:
        raise ValueError(
            f"--mc {args.mc}: the number of MC-dropout passes must lie in [{MC_RANGE[0]}, {MC_RANGE[1]}] "
            "(1 = deterministic)"
        )
    if args.max_instances < 0:  # (the NN service names its upper bound, PROTOCOL.md)
        raise ValueError(f"--max-instances {args.max_instances}: must be 0 (the best instance) or more")
    if args.max_instances and args.runtime == "onnx":
        raise ValueError("--max-instances runs through the services: not with --runtime onnx")
    if args.max_instances and args.prior:
        raise ValueError("--max-instances with --prior: a prior describes one instance")
    if bop_scene:
        return  # each image's camera is made from its own size
    for img in images:
        w, h = image_size(img)
        if (w, h) != (camera.width, camera.height):
            raise ValueError(
                f"{img}: the image is {w}x{h} but the camera (--camera {args.camera}) is "
                f"{camera.width}x{camera.height}: pass the camera these images were taken with"
            )


def keypoint_mismatch(args, keypoints, model_sha: str | None) -> str | None:
    """The refusal line when the keypoint set is not the one the model was trained on (None when it is, or when
    either hash is unknown)."""
    if not keypoints.sha256 or not model_sha or keypoints.sha256 == model_sha:
        return None
    return (
        f"--keypoints {args.keypoints} is keypoint set sha256 {keypoints.sha256}, but the model {args.model} "
        f"was trained on keypoint set sha256 {model_sha}: pass the keypoint file the model was trained on"
    )


def _model_sha(predictor) -> str | None:
    """The keypoint-set sha256 the loaded model was trained on (its load reply), or None."""
    return ((getattr(predictor, "model_info", None) or {}).get("model") or {}).get("keypoints_sha256")


def _sha_in(message: str) -> str | None:
    """The first sha256 (64 hex digits) in a service's error message, or None."""
    import re

    m = re.search(r"\b[0-9a-f]{64}\b", message or "")
    return m.group(0) if m else None


def _is_robot_keypoint_set(path) -> bool:
    """A keypoint set whose points are attached to robot links ("frame": "link")."""
    try:
        return json.loads(Path(path).read_text()).get("frame") == "link"
    except (OSError, ValueError, AttributeError):
        return False  # the regular reader reports what is wrong with the file


def _add_robot_fields(result: dict, robot) -> None:
    from keyloc.convert.robot import fused_keypoints

    result["pose"]["frame"] = "T_cam_base"
    result["joints"] = {"names": list(robot.robot.joint_names), "positions": [float(v) for v in robot.q]}
    if robot.prior_uv is not None:
        det = result["keypoints"]
        result["fused"] = fused_keypoints(
            robot.names,
            robot.prior_uv,
            robot.prior_cov,
            robot.prior_valid,
            [k["uv"] for k in det],
            [k["cov"] for k in det],
        )


@contextlib.contextmanager
def _predictor(args, keypoints, config):
    """The service Predictor (both services, started on loopback unless given), or with --runtime onnx the
    in-process OnnxPredictor (clients/onnx_predict.py: onnxruntime, no torch)."""
    if args.runtime == "onnx":
        from .onnx_predict import OnnxPredictor

        with OnnxPredictor(args.model, keypoints, config) as predictor:
            yield predictor
        return
    from clients.predictor import Predictor

    from .services import services

    with (
        services(args.scene, args.nn) as (scene_ep, nn_ep),
        Predictor(scene_ep, nn_ep, args.model, keypoints, config) as predictor,
    ):
        yield predictor


class _Refused(Exception):
    """An input predict refuses: the message is printed as one line after "keyloc predict: " (exit 1)."""


def _read_inputs(args):
    """(PnP spec, keypoint set or None for a robot, {image stem: camera} of a BOP scene or None, the camera,
    the images) of the command line, checked before any service starts; _Refused names what is wrong."""
    from clients.predictor import PnPSpec, load_keypoint_set
    from keyloc.camera import CameraFileError, load_camera

    image_path = Path(args.image)
    if not image_path.exists():
        raise _Refused(f"{image_path}: no such file or folder")
    bop_scene = image_path.is_dir() and (image_path / "scene_camera.json").exists()
    cameras = keypoints = spec = None
    try:
        if args.pnp is not None or args.ransac_px is not None:
            spec = PnPSpec.parse(
                args.pnp or "epnp_iterative", args.ransac_px if args.ransac_px is not None else 8.0
            )
        if not _is_robot_keypoint_set(args.keypoints):
            keypoints = load_keypoint_set(args.keypoints)
        if bop_scene:
            cameras = _bop_cameras(image_path)
            camera = next(iter(cameras.values()), None)
        elif args.camera is None:
            raise ValueError("--camera is required (except for a BOP scene folder)")
        else:
            camera = load_camera(args.camera)
    except (ValueError, CameraFileError, KeyError) as e:
        raise _Refused(str(e)) from None
    images = _images(image_path)
    if bop_scene:
        images = [p for p in images if p.stem in cameras]
    if not images or camera is None:
        raise _Refused(f"{image_path}: no images")
    try:
        check_inputs(args, images, camera, bop_scene)
    except ValueError as e:
        raise _Refused(str(e)) from None
    return spec, keypoints, cameras, camera, images


def _priors(args, keypoints, camera):
    """(keypoint set, robot inputs or None, prior_uv, prior_valid). A robot: the joint angles (--prior
    joints.json) put the link keypoints in the base frame, so PnP gives T_cam_base (DREAM); with T_cam_base
    known too, FK also gives the prior heatmaps (PK-ROKED)."""
    from clients.predictor import KeypointSet, load_prior

    if _is_robot_keypoint_set(args.keypoints):
        from keyloc.convert.robot import robot_inputs

        if not args.prior:
            raise _Refused(
                "a robot keypoint set needs --prior joints.json: the joint angles give the keypoints' "
                "base-frame positions for PnP"
            )
        try:
            robot = robot_inputs(args.prior, args.keypoints, camera.K, args.camera)
        except (ValueError, KeyError, OSError) as e:
            raise _Refused(f"prior: {e}") from None
        keypoints = KeypointSet(robot.names, robot.xyz_base, robot.sha256, None, 1.0, Path(args.keypoints))
        return keypoints, robot, robot.prior_uv, robot.prior_valid
    if args.prior:
        try:
            return keypoints, None, *load_prior(args.prior, keypoints, camera.K)
        except (ValueError, KeyError, json.JSONDecodeError) as e:
            raise _Refused(f"prior: {e}") from None
    return keypoints, None, None, None


def _write_result(args, img_path: Path, image, result: dict, camera, mesh, batch: bool) -> list[str]:
    """The result JSON (and overlay) of one image; the paths written."""
    out = Path(args.out)
    res_path = out / f"{img_path.stem}.json" if batch else out
    res_path.parent.mkdir(parents=True, exist_ok=True)
    res_path.write_text(json.dumps(result, indent=1))
    written = [str(res_path)]
    if args.overlay:
        ov = Path(args.overlay) / f"{img_path.stem}.png" if batch else Path(args.overlay)
        write_overlay(ov, image, result, camera, mesh, args.sigma)
        written.append(str(ov))
    if args.json:
        print(json.dumps(result))
    return written


def run(args) -> int:
    from clients.predictor import PredictConfig
    from protocol.client import RemoteError, ServiceTimeout

    try:
        spec, keypoints, cameras, camera, images = _read_inputs(args)
        keypoints, robot, prior_uv, prior_valid = _priors(args, keypoints, camera)
    except _Refused as e:
        print(f"keyloc predict: {e}", file=sys.stderr)
        return 1
    batch = Path(args.image).is_dir()
    config = PredictConfig(
        pnp=spec, mc=args.mc, min_score=args.min_score, cov_method=args.cov_method,
        encoding=args.image_encoding, refine=args.refine,
    )  # fmt: skip
    mesh = load_mesh_for_overlay(keypoints) if args.overlay and robot is None else None
    status, n_pose, n_valid, model_sha = 0, 0, 0, None
    written: list[str] = []
    try:
        with _predictor(args, keypoints, config) as predictor:
            model_sha = _model_sha(predictor)
            refusal = keypoint_mismatch(args, keypoints, model_sha)
            if refusal:
                print(f"keyloc predict: {refusal}", file=sys.stderr)
                return 1
            for img_path in images:
                if cameras is not None:
                    camera = cameras[img_path.stem]
                image, decode_ms = read_image(img_path)
                if args.max_instances:
                    result = predictor.predict_instances(image, camera, args.max_instances, decode_ms)
                    posed = [r for r in result["instances"] if r["pose"].get("success")]
                else:
                    result = predictor.predict(image, camera, prior_uv, prior_valid, decode_ms=decode_ms)
                    posed = [result] if result["pose"].get("success") else []
                result["image"] = str(img_path)
                if robot is not None:
                    _add_robot_fields(result, robot)
                written += _write_result(args, img_path, image, result, camera, mesh, batch)
                if not posed:
                    status = 2
                else:
                    n_pose += 1
                    n_valid += any(bool((r.get("confidence") or {}).get("valid")) for r in posed)
    except RemoteError as e:
        # the NN service refuses a keypoint set that is not the model's (field keypoints_sha256)
        refusal = None
        if e.field == "keypoints_sha256":
            refusal = keypoint_mismatch(args, keypoints, model_sha or _sha_in(e.message))
        print(f"keyloc predict: {refusal or e}", file=sys.stderr)
        return 1
    except (ServiceTimeout, ValueError, RuntimeError) as e:
        print(f"keyloc predict: {e}", file=sys.stderr)
        return 1
    stream = sys.stderr if args.json else sys.stdout
    for w in written:
        print(f"wrote {w}", file=stream)
    if batch:
        print(f"predict: {n_pose} of {len(images)} images with a pose, {n_valid} valid", file=stream)
    return status
