"""The solve_pnp op: the handler's boundary checks, and one round trip through a real scene_server."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from keyloc.convert.pnp import solve_pnp
from keyloc.convert.refine import so3_exp
from protocol.client import Client
from protocol.errors import OpError, RemoteError
from scene_server.ops_convert import handle_solve_pnp

K = [[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]


def correspondences(n=10, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-0.05, 0.05, (n, 3))
    R = so3_exp(np.array([0.3, -0.2, 0.5]))
    t = np.array([0.02, -0.01, 0.6])
    uv, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, np.array(K), None)
    uv = uv.reshape(-1, 2) + rng.normal(0, 0.5, (n, 2))
    cov = np.tile(np.diag([0.25, 0.25]), (n, 1, 1))
    return X, uv, cov, R, t


def test_handler_returns_the_library_result_as_plain_json():
    X, uv, cov, _, _ = correspondences()
    result, bufs = handle_solve_pnp({"K": K, "refine": "weighted"}, {"xyz": X, "uv": uv, "cov": cov})
    ref = solve_pnp(X, uv, np.array(K), refine="weighted", cov=cov)
    assert bufs == {}
    assert result["method"] == "epnp_iterative+weighted" and result["frame"] == "T_cam_model"
    np.testing.assert_array_equal(np.array(result["R"]), ref.R)
    np.testing.assert_array_equal(np.array(result["cov6"]), ref.cov6)
    assert result["inliers"] == list(range(10))
    assert len(result["residuals_px"]) == 10


@pytest.mark.parametrize(
    "args,buffers,field",
    [
        ({"K": K, "method": "dlt"}, None, "method"),
        ({"K": K, "refine": "gauss"}, None, "refine"),
        ({"K": K, "dist": [0.1, 0.2, 0.3]}, None, "dist"),
        ({"K": [[1, 0], [0, 1]]}, None, "K"),
        ({"K": K}, {"uv": np.zeros((10, 2))}, "xyz"),
        ({"K": K}, {"xyz": np.zeros((10, 3)), "uv": np.zeros((9, 2))}, "uv"),
        ({"K": K}, {"xyz": np.zeros((10, 3)), "uv": np.zeros((10, 2), np.float32)}, "uv"),
        ({"K": K, "refine": "weighted"}, None, "cov"),
    ],
)
def test_handler_names_the_bad_field(args, buffers, field):
    X, uv, _, _, _ = correspondences()
    with pytest.raises(OpError) as e:
        handle_solve_pnp(args, buffers if buffers is not None else {"xyz": X, "uv": uv})
    assert e.value.code == "bad_request" and e.value.field == field


def test_solve_pnp_over_the_socket(scene_service):
    X, uv, cov, R, t = correspondences()
    with Client(scene_service) as c:
        result, _ = c.call("solve_pnp", {"K": K, "refine": "weighted"}, {"xyz": X, "uv": uv, "cov": cov})
        assert result["success"]
        assert np.degrees(np.linalg.norm(cv2.Rodrigues(np.array(result["R"]) @ R.T)[0])) < 1.0
        assert np.linalg.norm(np.array(result["t"]) - t) < 5e-3
        with pytest.raises(RemoteError) as e:
            c.call("solve_pnp", {"K": K, "method": "iterative"}, {"xyz": X[:5], "uv": uv[:5]})
        assert e.value.code == "not_enough_keypoints" and e.value.field == "uv"
