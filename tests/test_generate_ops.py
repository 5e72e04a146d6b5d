"""The Generate ops over a real scene_server process: load_mesh, render, raycast, project, seed."""

from __future__ import annotations

import numpy as np
import pytest
from generate_fixtures import K_ASYM, textured_box

from keyloc.keypoints import from_json, surface_distance
from keyloc.mesh import load_mesh
from protocol.client import Client
from protocol.errors import RemoteError

R0 = np.eye(3)
T0 = np.array([0.0, 0.0, 0.7])
W, H = 640, 480


@pytest.fixture(scope="module")
def box_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("ops") / "box.obj"
    textured_box().export(p)
    return p


@pytest.fixture(scope="module")
def client(scene_service):
    c = Client(scene_service)
    yield c
    c.close()


@pytest.fixture(scope="module")
def mesh_id(client, box_path):
    res, _ = client.call("load_mesh", {"path": str(box_path), "units": "auto"}, timeout_s=60)
    return res["mesh_id"]


def base(mesh_id, **kw):
    return {"mesh_id": mesh_id, "K": K_ASYM.tolist(), "R": R0.tolist(), "t": T0.tolist(), **kw}


def test_load_mesh_reports_stats(client, box_path, mesh_id):
    res, _ = client.call("load_mesh", {"path": str(box_path)}, timeout_s=60)
    lm = load_mesh(box_path)
    assert res["mesh_id"] == mesh_id == f"{lm.sha256[:16]}-m"
    assert res["n_faces"] == 12 and res["units"] == "m" and res["textured"]
    assert res["diameter"] == pytest.approx(lm.diameter)


def test_load_mesh_bad_path_names_the_field(client):
    with pytest.raises(RemoteError) as e:
        client.call("load_mesh", {"path": "/nonexistent/x.ply"}, timeout_s=30)
    assert e.value.code == "bad_request" and e.value.field == "path"


def test_render_returns_rgb_depth_and_mask(client, mesh_id):
    res, bufs = client.call("render", base(mesh_id, width=W, height=H, options={"face_id": True}))
    assert bufs["rgb"].shape == (H, W, 3) and bufs["rgb"].dtype == np.uint8
    depth, mask = bufs["depth"], bufs["mask"]
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    # the principal point looks at the front face of the box (z = 0.7 - 0.05)
    assert depth[252, 300] == pytest.approx(0.65, abs=1e-6)
    assert mask.sum() == res["mask_pixels"] == (depth > 0).sum()
    assert bufs["face_id"][252, 300] >= 0 and bufs["face_id"][0, 0] == -1


def test_render_unknown_mesh_is_a_bad_request(client):
    with pytest.raises(RemoteError) as e:
        client.call("render", base("nope", width=W, height=H))
    assert e.value.code == "bad_request" and e.value.field == "mesh_id"


def test_raycast_single_hit_and_miss(client, mesh_id):
    hit, _ = client.call("raycast", base(mesh_id, uv=[300.25, 251.75]))
    assert hit["hit"] is True
    np.testing.assert_allclose(hit["xyz"], [0.0, 0.0, -0.05], atol=1e-12)
    assert hit["normal"] == pytest.approx([0, 0, -1]) and hit["z"] == pytest.approx(0.65, abs=1e-12)
    miss, _ = client.call("raycast", base(mesh_id, uv=[2.0, 2.0]))
    assert miss == {"hit": False, "xyz": None, "normal": None, "face": None, "z": None}


def test_raycast_many_rays_in_buffers(client, mesh_id):
    rng = np.random.default_rng(0)
    uv = np.column_stack([rng.uniform(0, W, 10_000), rng.uniform(0, H, 10_000)])
    res, bufs = client.call("raycast", base(mesh_id), {"uv": uv})
    assert res["n"] == 10_000 and res["n_hit"] == int(bufs["hit"].sum()) > 500
    assert np.isnan(bufs["xyz"][~bufs["hit"]]).all() and (bufs["face"][~bufs["hit"]] == -1).all()


def test_project_with_visibility(client, mesh_id):
    pts = [[0.0, 0.0, -0.05], [0.0, 0.0, 0.05], [3.0, 0.0, 0.0]]
    res, _ = client.call("project", base(mesh_id, points=pts, width=W, height=H))
    assert res["vis"] == [3, 2, 0]
    assert res["uv"][0] == pytest.approx([300.25, 251.75])
    assert res["z"] == pytest.approx([0.65, 0.75, 0.7])


def test_project_without_mesh_gives_unknown_visibility(client):
    args = {"K": K_ASYM.tolist(), "R": R0.tolist(), "t": T0.tolist(), "width": W, "height": H}
    res, _ = client.call("project", {**args, "points": [[0.0, 0.0, 0.0]]})
    assert res["vis"] == [4] and res["tol_m"] is None


def test_seed_returns_a_valid_keypoint_file(client, mesh_id, box_path, tmp_path):
    out = tmp_path / "kp.json"
    res, _ = client.call(
        "seed",
        {"mesh_id": mesh_id, "method": "fps", "n": 8, "seed": 0, "views": 6, "out": str(out)},
        timeout_s=120,
    )
    ks = from_json(res["keypoints"])
    assert len(ks.keypoints) == 8 and ks.seeder.method == "fps"
    assert out.exists() and res["path"] == str(out)
    lm = load_mesh(box_path)
    assert surface_distance(lm.mesh, ks.xyz).max() < 1e-9


def test_render_several_objects_and_project_behind_an_occluder(client, mesh_id):
    """Two copies of the box, one behind the other: instance buffer, and the far one's front centre occluded."""
    near = {"mesh_id": mesh_id, "R": R0.tolist(), "t": T0.tolist()}
    far = {"mesh_id": mesh_id, "R": R0.tolist(), "t": [0.0, 0.0, 1.2]}
    _, bufs = client.call(
        "render",
        {"objects": [near, far], "K": K_ASYM.tolist(), "width": W, "height": H, "options": {"rgb": False}},
    )
    inst = bufs["instance"]
    assert inst[252, 300] == 1 and inst[252, 30] == 0 and set(np.unique(inst)) <= {0, 1, 2}
    args = {
        "mesh_id": mesh_id,
        "K": K_ASYM.tolist(),
        "R": R0.tolist(),
        "t": [0.0, 0.0, 1.2],
        "width": W,
        "height": H,
    }
    res, _ = client.call("project", {**args, "points": [[0.0, 0.0, -0.05]], "others": [near]})
    assert res["vis"] == [1]
    res, _ = client.call("project", {**args, "points": [[0.0, 0.0, -0.05]]})
    assert res["vis"] == [3]
