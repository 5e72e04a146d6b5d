"""The scene service's `score` op: per-estimate pose errors from convert.pose_error and keypoint_error.

N estimates (R_est, t_est) are scored against N GT poses (R_gt, t_gt) of one object, given as a loaded mesh
(`mesh_id`) or as model points (+ faces). Everything on the wire is in metres and radians; see
PROTOCOL.md (score) for the fields, units and errors.
"""

from __future__ import annotations

import numpy as np

from keyloc.convert.symmetry import MAX_SYM_DISC_STEP, symmetry_transformations
from keyloc.score import keypoint_error as ke
from keyloc.score import pose_error as pe
from protocol import validate as V
from protocol.errors import OpError
from protocol.service import Service
from scene_server.state import SceneState

METRICS = ("add", "adi", "ad", "re", "te", "proj", "mssd", "mspd", "acpd", "mcpd", "iou", "rperr", "vsd")
_NEEDS_K = {"proj", "mspd", "iou", "rperr", "vsd"}
_NEEDS_FACES = {"iou", "vsd"}
_RESULT_KEY = {
    "add": "add_m",
    "adi": "adi_m",
    "ad": "ad_m",
    "re": "re_rad",
    "te": "te_m",
    "proj": "proj_px",
    "mssd": "mssd_m",
    "mspd": "mspd_px",
    "acpd": "acpd_m",
    "mcpd": "mcpd_m",
    "iou": "iou",
    "rperr": "rperr_px",
    "vsd": "vsd",
}
MAX_ESTIMATES = 4096
# N × model points × symmetries above this would block the socket loop for many seconds.
MAX_POINT_WORK = 200_000_000
DEFAULT_VSD_TAUS = [round(0.05 * i, 2) for i in range(1, 11)]


def _poses(args: dict, buffers: dict, name: str, shape: tuple, n: int | None) -> np.ndarray:
    """A pose array from a float64 buffer, else from a nested list in args; [N, ...] with N = n if given."""
    want = (n,) + shape
    if name in buffers:
        return V.get_array(buffers, name, ("float64",), want)
    if name in args:
        return V.get_matrix(args, name, want)
    raise OpError("bad_request", f"{name}: is required (a float64 buffer or a nested list in args)", name)


def _symmetries(args: dict) -> tuple[np.ndarray, np.ndarray]:
    if "model_info" in args and "symmetries" in args:
        raise OpError("bad_request", "give model_info or symmetries, not both", "symmetries")
    if "model_info" in args:
        info = args["model_info"]
        if not isinstance(info, dict):
            raise OpError(
                "bad_request", "model_info: must be an object (a models_info.json entry)", "model_info"
            )
        step = V.get_float(args, "max_sym_disc_step", MAX_SYM_DISC_STEP, lo=1e-4, hi=1.0)
        unit = V.get_float(args, "model_info_unit_to_m", 1e-3, lo=1e-9)
        try:
            return symmetry_transformations(info, step, unit)
        except (KeyError, TypeError, ValueError) as e:
            raise OpError("bad_request", f"model_info: malformed symmetries ({e})", "model_info") from None
    syms = args.get("symmetries")
    if syms is None:
        return np.eye(3)[None], np.zeros((1, 3))
    if not isinstance(syms, list):
        raise OpError("bad_request", "symmetries: must be a list of {R, t}", "symmetries")
    Rs, ts = [np.eye(3)], [np.zeros(3)]
    for i, s in enumerate(syms):
        if not isinstance(s, dict):
            raise OpError("bad_request", f"symmetries[{i}]: must be an object with R and t", "symmetries")
        try:
            R = V.get_rotation(s, "R", tol=1e-4)
            t = V.get_matrix(s, "t", (3,))
        except OpError as e:
            raise OpError("bad_request", f"symmetries[{i}].{e.field}: {e.message}", "symmetries") from None
        if np.allclose(R, np.eye(3), atol=1e-12) and np.allclose(t, 0.0, atol=1e-12):
            continue  # the identity is always included once
        Rs.append(R)
        ts.append(t)
    return np.stack(Rs), np.stack(ts)


def _model(
    args: dict, buffers: dict, state: SceneState
) -> tuple[np.ndarray, np.ndarray | None, float | None]:
    mesh_id = args.get("mesh_id")
    if mesh_id is not None:
        mesh_id = V.get_str(args, "mesh_id")
        if "model_points" in buffers:
            raise OpError("bad_request", "give mesh_id or model_points, not both", "model_points")
        with state.lock:
            loaded = state.meshes.get(mesh_id)
        if loaded is None:
            raise OpError(
                "bad_request", f"mesh_id: no loaded mesh {mesh_id!r} (call load_mesh first)", "mesh_id"
            )
        mesh = loaded.mesh
        diameter = getattr(loaded, "diameter", None)
        return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), diameter
    pts = V.get_array(buffers, "model_points", ("float64",), (None, 3), required=False)
    if pts is None:
        raise OpError("bad_request", "mesh_id or the model_points buffer is required", "model_points")
    if len(pts) == 0:
        raise OpError("bad_request", "model_points: is empty", "model_points")
    faces = V.get_array(buffers, "model_faces", ("int32", "int64"), (None, 3), required=False)
    if faces is not None:
        faces = faces.astype(np.int64)
        if faces.size and (faces.min() < 0 or faces.max() >= len(pts)):
            raise OpError("bad_request", "model_faces: index out of range of model_points", "model_faces")
    return pts, faces, None


def handle_score(args: dict, buffers: dict[str, np.ndarray], state: SceneState) -> tuple[dict, dict]:
    K = V.get_K(args) if args.get("K") is not None else None
    metrics = args.get("metrics")
    if metrics is None:
        metrics = ["add", "adi", "ad", "re", "te", "mssd", "acpd", "mcpd"] + (
            ["proj", "mspd"] if K is not None else []
        )
    if not isinstance(metrics, list) or not metrics or not all(isinstance(m, str) for m in metrics):
        raise OpError("bad_request", "metrics: must be a non-empty list of metric names", "metrics")
    unknown = [m for m in metrics if m not in METRICS]
    if unknown:
        raise OpError("bad_request", f"metrics: unknown {unknown}; known: {list(METRICS)}", "metrics")
    metrics = list(dict.fromkeys(metrics))
    if K is None and _NEEDS_K.intersection(metrics):
        raise OpError("bad_request", f"K: is required for {sorted(_NEEDS_K.intersection(metrics))}", "K")

    R_est = _poses(args, buffers, "R_est", (3, 3), None)
    n = R_est.shape[0]
    if n == 0:
        raise OpError("bad_request", "R_est: needs at least one estimate", "R_est")
    if n > MAX_ESTIMATES:
        raise OpError("too_large", f"R_est: at most {MAX_ESTIMATES} estimates per call, got {n}", "R_est")
    t_est = _poses(args, buffers, "t_est", (3,), n)
    R_gt = _poses(args, buffers, "R_gt", (3, 3), n)
    t_gt = _poses(args, buffers, "t_gt", (3,), n)

    pts, faces, mesh_diameter = _model(args, buffers, state)
    if faces is None and _NEEDS_FACES.intersection(metrics):
        raise OpError(
            "bad_request",
            f"model_faces: needed for {sorted(_NEEDS_FACES.intersection(metrics))}",
            "model_faces",
        )
    syms = _symmetries(args)
    if n * len(pts) * len(syms[0]) > MAX_POINT_WORK:
        raise OpError(
            "too_large",
            f"R_est: {n} estimates x {len(pts)} points x {len(syms[0])} symmetries exceeds {MAX_POINT_WORK}",
            "R_est",
        )
    if "diameter_m" in args:
        diameter = V.get_float(args, "diameter_m", lo=1e-12)
    else:
        diameter = mesh_diameter if mesh_diameter is not None else pe.model_diameter(pts)
    symmetric = V.get_bool(args, "symmetric", len(syms[0]) > 1)
    correct_k = V.get_float(args, "correct_k", 0.1, lo=0.0)

    kp3d = uv_gt = kp_mask = None
    if "rperr" in metrics:
        kp3d = V.get_array(buffers, "kp3d", ("float64",), (None, 3))
        uv_gt = V.get_array(buffers, "uv_gt", ("float64",), (n, kp3d.shape[0], 2))
        kp_mask = V.get_array(buffers, "kp_mask", ("bool",), (n, kp3d.shape[0]), required=False)
    depth = None
    taus = DEFAULT_VSD_TAUS
    delta = 0.015
    if "vsd" in metrics:
        depth = V.get_array(buffers, "depth", ("float32", "float64"), (None, None))
        delta = V.get_float(args, "vsd_delta_m", 0.015, lo=0.0)
        taus_arr = V.get_matrix(args, "vsd_taus", (None,), default=taus)
        if taus_arr.size == 0 or np.any(taus_arr <= 0):
            raise OpError("bad_request", "vsd_taus: must be a non-empty list of positive numbers", "vsd_taus")
        taus = taus_arr.tolist()

    out: dict[str, list] = {_RESULT_KEY[m]: [] for m in metrics}
    for i in range(n):
        Re, te_, Rg, tg = R_est[i], t_est[i], R_gt[i], t_gt[i]
        done: dict[str, float] = {}
        for m in metrics:
            if m == "vsd":
                out["vsd"].append(
                    pe.vsd(
                        Re, te_, Rg, tg, depth.astype(np.float64), K, delta, taus, True, diameter, pts, faces
                    )
                )
                continue
            same = "adi" if symmetric else "add"
            if m == "ad" and same in done:  # "ad" is one of the two: do not compute it twice
                done[m] = done[same]
            else:
                done[m] = _one(m, Re, te_, Rg, tg, K, pts, faces, syms, symmetric, i, kp3d, uv_gt, kp_mask)
            out[_RESULT_KEY[m]].append(done[m])
    # JSON has no NaN: an undefined value (e.g. RPErr with every keypoint masked out) is null.
    out = {k: [_finite_or_none(v) for v in vals] for k, vals in out.items()}
    result: dict = {
        "n": n,
        "metrics": metrics,
        "errors": out,
        "diameter_m": float(diameter),
        "n_symmetries": int(len(syms[0])),
        "symmetric": bool(symmetric),
    }
    if "ad" in metrics:
        result["correct_k"] = correct_k
        result["bop_correct"] = [
            e is not None and pe.bop_correct(e, diameter, correct_k) for e in out["ad_m"]
        ]
    if "vsd" in metrics:
        result["vsd_taus"] = taus
        result["vsd_delta_m"] = delta
    return result, {}


def _finite_or_none(v):
    if isinstance(v, list):
        return [_finite_or_none(x) for x in v]
    return float(v) if np.isfinite(v) else None


def _one(m, Re, te_, Rg, tg, K, pts, faces, syms, symmetric, i, kp3d, uv_gt, kp_mask) -> float:
    if m in ("add", "adi"):
        return getattr(pe, m)(Re, te_, Rg, tg, pts)
    if m in ("mssd", "acpd", "mcpd"):
        return getattr(pe, m)(Re, te_, Rg, tg, pts, syms)
    if m == "ad":
        return pe.ad(Re, te_, Rg, tg, pts, symmetric)
    if m == "re":
        return pe.re_rad(Re, Rg)
    if m == "te":
        return pe.te(te_, tg)
    if m == "proj":
        return pe.proj(Re, te_, Rg, tg, K, pts)
    if m == "mspd":
        return pe.mspd(Re, te_, Rg, tg, K, pts, syms)
    if m == "iou":
        return pe.iou_silhouette(Re, te_, Rg, tg, K, pts, faces)
    if m == "rperr":
        return ke.rperr(Re, te_, K, kp3d, uv_gt[i], None if kp_mask is None else kp_mask[i])
    raise AssertionError(m)  # pragma: no cover - validated above


def register(svc: Service, state: SceneState) -> None:
    svc.register(
        "score", lambda args, buffers: handle_score(args, buffers, state), idempotent=True, long=True
    )
