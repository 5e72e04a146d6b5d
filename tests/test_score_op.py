"""The `score` op: the handler's fields and boundary checks, and round trips through a real scene_server."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from keyloc.convert.symmetry import rotation_about_axis
from keyloc.mesh import load_mesh
from keyloc.score import pose_error as pe
from protocol.client import Client
from protocol.errors import OpError, RemoteError
from scene_server.ops_score import handle_score
from scene_server.state import SceneState

K = [[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]
BOX = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
R_G = rotation_about_axis(0.7, [0.3, -1.0, 0.5])
T_G = np.array([0.02, -0.01, 0.6])
Z180 = rotation_about_axis(math.pi, [0, 0, 1])


def poses():
    """Three estimates: the GT, a 13 mm translation, and the box's 180° symmetric pose."""
    R_est = np.stack([R_G, R_G, R_G @ Z180])
    t_est = np.stack([T_G, T_G + [0.003, -0.004, 0.012], T_G])
    return R_est, t_est, np.stack([R_G] * 3), np.stack([T_G] * 3)


def box_buffers():
    R_est, t_est, R_gt, t_gt = poses()
    return {
        "R_est": R_est,
        "t_est": t_est,
        "R_gt": R_gt,
        "t_gt": t_gt,
        "model_points": np.asarray(BOX.vertices, np.float64),
        "model_faces": np.asarray(BOX.faces, np.int64),
    }


BOX_INFO_MM = {
    "symmetries_discrete": [np.block([[Z180, np.zeros((3, 1))], [np.zeros((1, 3)), 1]]).ravel().tolist()]
}


def test_handler_scores_each_estimate_with_the_library_functions():
    bufs = box_buffers()
    result, out_bufs = handle_score({"K": K, "model_info": BOX_INFO_MM}, bufs, SceneState())
    assert out_bufs == {}
    assert result["n"] == 3 and result["n_symmetries"] == 2 and result["symmetric"] is True
    e = result["errors"]
    assert set(e) == {
        "add_m",
        "adi_m",
        "ad_m",
        "re_rad",
        "te_m",
        "mssd_m",
        "acpd_m",
        "mcpd_m",
        "proj_px",
        "mspd_px",
    }
    assert e["add_m"][0] == 0.0 and e["add_m"][1] == pytest.approx(0.013)
    assert e["te_m"][1] == pytest.approx(0.013)
    assert e["re_rad"][2] == pytest.approx(math.pi, abs=1e-7)
    assert e["mssd_m"][2] == pytest.approx(0.0, abs=1e-12) and e["adi_m"][2] == pytest.approx(0.0, abs=1e-12)
    assert e["ad_m"] == e["adi_m"]  # symmetric object: BOP's "ad" is ADI
    assert e["mcpd_m"] == e["mssd_m"]
    assert e["proj_px"][1] == pe.proj(
        bufs["R_est"][1], bufs["t_est"][1], R_G, T_G, np.array(K), bufs["model_points"]
    )
    assert result["diameter_m"] == pytest.approx(math.sqrt(0.1**2 + 0.06**2 + 0.04**2))
    assert result["bop_correct"] == [True, False, True]  # 13 mm is not below 0.1 x 124.1 mm


def test_iou_rperr_and_vsd_on_request():
    bufs = box_buffers()
    kp3d = np.asarray(BOX.vertices[:4], np.float64)
    uv = (kp3d @ R_G.T + T_G) @ np.array(K).T
    bufs["kp3d"] = kp3d
    bufs["uv_gt"] = np.stack([uv[:, :2] / uv[:, 2:]] * 3)
    bufs["depth"] = pe.render_depth(BOX.vertices, BOX.faces, np.array(K), R_G, T_G, 640, 480).astype(
        np.float32
    )
    result, _ = handle_score({"K": K, "metrics": ["iou", "rperr", "vsd"]}, bufs, SceneState())
    e = result["errors"]
    assert e["iou"][0] == pytest.approx(1.0) and e["iou"][2] == pytest.approx(1.0)  # the box looks the same
    assert 0.0 < e["iou"][1] < 1.0
    assert e["rperr_px"][0] == pytest.approx(0.0, abs=1e-9) and e["rperr_px"][2] > 10
    assert e["vsd"][0] == [0.0] * 10 and len(result["vsd_taus"]) == 10
    assert "bop_correct" not in result


def test_a_loaded_mesh_is_scored_by_mesh_id(tmp_path):
    path = tmp_path / "box.ply"
    BOX.export(path)
    state = SceneState()
    state.meshes["box"] = load_mesh(path, units="m")
    bufs = {k: v for k, v in box_buffers().items() if not k.startswith("model_")}
    result, _ = handle_score({"mesh_id": "box", "metrics": ["add", "iou"], "K": K}, bufs, state)
    assert result["errors"]["add_m"][1] == pytest.approx(0.013)
    assert result["diameter_m"] == pytest.approx(state.meshes["box"].diameter)


def test_explicit_symmetries_in_metres_and_nested_list_poses():
    R_est, t_est, R_gt, t_gt = poses()
    args = {
        "R_est": R_est.tolist(),
        "t_est": t_est.tolist(),
        "R_gt": R_gt.tolist(),
        "t_gt": t_gt.tolist(),
        "symmetries": [{"R": Z180.tolist(), "t": [0.0, 0.0, 0.0]}],
        "metrics": ["mssd", "ad"],
        "symmetric": False,
    }
    result, _ = handle_score(args, {"model_points": np.asarray(BOX.vertices, np.float64)}, SceneState())
    assert result["n_symmetries"] == 2
    assert result["errors"]["mssd_m"][2] == pytest.approx(0.0, abs=1e-12)
    assert result["errors"]["ad_m"][2] > 0.05  # symmetric=False: "ad" is ADD


@pytest.mark.parametrize(
    "args,drop,replace,field",
    [
        ({"metrics": ["add", "volume"]}, None, None, "metrics"),
        ({"metrics": ["proj"]}, None, None, "K"),
        ({}, "R_est", None, "R_est"),
        ({}, None, ("t_est", np.zeros((2, 3))), "t_est"),
        ({}, None, ("R_gt", np.zeros((3, 3, 3), np.float32)), "R_gt"),
        ({}, "model_points", None, "model_points"),
        ({"metrics": ["iou"], "K": K}, "model_faces", None, "model_faces"),
        ({"mesh_id": "nope"}, "model_points", None, "mesh_id"),
        (
            {"symmetries": [{"R": [[1, 0, 0], [0, 1, 0], [0, 0, 2]], "t": [0, 0, 0]}]},
            None,
            None,
            "symmetries",
        ),
        ({"model_info": BOX_INFO_MM, "symmetries": []}, None, None, "symmetries"),
        ({"diameter_m": -1.0}, None, None, "diameter_m"),
        ({"metrics": ["vsd"], "K": K}, None, None, "depth"),
        ({"metrics": ["rperr"], "K": K}, None, None, "kp3d"),
    ],
)
def test_handler_names_the_bad_field(args, drop, replace, field):
    bufs = box_buffers()
    if drop:
        bufs.pop(drop)
    if replace:
        bufs[replace[0]] = replace[1]
    with pytest.raises(OpError) as e:
        handle_score(args, bufs, SceneState())
    assert e.value.code == "bad_request" and e.value.field == field


def test_too_much_work_is_refused_as_too_large():
    bufs = box_buffers()
    n = 5000
    for k in ("R_est", "R_gt"):
        bufs[k] = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    for k in ("t_est", "t_gt"):
        bufs[k] = np.zeros((n, 3))
    with pytest.raises(OpError) as e:
        handle_score({}, bufs, SceneState())
    assert e.value.code == "too_large" and e.value.field == "R_est"


def test_score_over_a_real_socket(scene_service):
    with Client(scene_service) as c:
        info, _ = c.call("info", timeout_s=10)
        ops = {o["name"] if isinstance(o, dict) else o: o for o in info["ops"]}
        assert "score" in ops
        result, bufs = c.call("score", {"K": K, "model_info": BOX_INFO_MM}, box_buffers(), timeout_s=30)
        assert bufs == {}
        assert result["errors"]["add_m"][1] == pytest.approx(0.013)
        assert result["errors"]["mssd_m"][2] == pytest.approx(0.0, abs=1e-12)
        with pytest.raises(RemoteError) as e:
            c.call("score", {"metrics": ["proj"]}, box_buffers(), timeout_s=30)
        assert e.value.code == "bad_request" and e.value.field == "K"


def test_score_a_mesh_loaded_over_the_socket(scene_service, tmp_path):
    path = tmp_path / "box_score.ply"
    BOX.export(path)
    bufs = {k: v for k, v in box_buffers().items() if not k.startswith("model_")}
    with Client(scene_service) as c:
        loaded, _ = c.call("load_mesh", {"path": str(path), "units": "m"}, timeout_s=30)
        args = {"mesh_id": loaded["mesh_id"], "K": K, "metrics": ["add", "iou"], "model_info": BOX_INFO_MM}
        result, _ = c.call("score", args, bufs, timeout_s=30)
    assert result["errors"]["add_m"][1] == pytest.approx(0.013)
    assert result["errors"]["iou"][2] == pytest.approx(1.0)  # the symmetric pose has the same silhouette
    assert result["diameter_m"] == pytest.approx(loaded["diameter"])
