"""The scene service's `solve_pnp` op: a thin adapter from the wire to convert.pnp.solve_pnp.

Request args: method (str, default "epnp_iterative"), ransac (bool, false), ransac_px (number > 0, 8.0),
refine (null | "lm" | "weighted", null), K (3x3), dist (null or 4/5/8/12/14 OpenCV coefficients).
Buffers: xyz float64 [N,3] (model points, m), uv float64 [N,2] (px), optional cov float64 [N,2,2] (px²).
Result: the PnPResult as JSON (R, t, frame, method, inliers, reproj_err_px, cov6, success, requested, notes)
plus residuals_px [N]. See PROTOCOL.md (solve_pnp).
"""

from __future__ import annotations

import numpy as np

from keyloc.convert.pnp import DEFAULT_METHOD, DEFAULT_RANSAC_PX, METHODS, PnPError, solve_pnp
from protocol import validate as V
from protocol.errors import OpError
from protocol.service import Service
from scene_server.state import SceneState

_DIST_LENGTHS = (4, 5, 8, 12, 14)


def handle_solve_pnp(args: dict, buffers: dict[str, np.ndarray]) -> tuple[dict, dict]:
    method = V.get_str(args, "method", DEFAULT_METHOD, choices=METHODS)
    ransac = V.get_bool(args, "ransac", False)
    ransac_px = V.get_float(args, "ransac_px", DEFAULT_RANSAC_PX, lo=1e-6)
    refine = args.get("refine")
    if refine is not None:
        refine = V.get_str(args, "refine", choices=("lm", "weighted"))
    K = V.get_K(args)
    dist = V.get_matrix(args, "dist", (None,), default=None)
    if dist is not None and dist.size not in _DIST_LENGTHS:
        raise OpError("bad_request", f"dist: must have {list(_DIST_LENGTHS)} coefficients", "dist")
    xyz = V.get_array(buffers, "xyz", ("float64",), (None, 3))
    uv = V.get_array(buffers, "uv", ("float64",), (xyz.shape[0], 2))
    cov = V.get_array(buffers, "cov", ("float64",), (xyz.shape[0], 2, 2), required=False)
    try:
        res = solve_pnp(
            xyz, uv, K, dist=dist, method=method, ransac=ransac, ransac_px=ransac_px, refine=refine, cov=cov
        )
    except PnPError as e:
        raise OpError(e.code, e.message, e.field, **e.extra) from None
    out = res.to_json()
    out["residuals_px"] = None if res.residuals_px is None else res.residuals_px.tolist()
    return out, {}


def register(svc: Service, state: SceneState) -> None:
    svc.register("solve_pnp", handle_solve_pnp, idempotent=True, long=False)
