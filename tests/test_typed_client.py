"""protocol/typed.py: one method per op of the op table, the args and buffers each builds (the same header bytes
as the hand-built calls it replaced), and round trips against real services on loopback."""

from __future__ import annotations

import inspect
import json
from types import SimpleNamespace

import numpy as np
import pytest
from generate_fixtures import K_ASYM, textured_box

from protocol import envelope as E
from protocol.client import Client
from protocol.errors import RemoteError
from protocol.ops import OPS
from protocol.typed import OMIT, NNClient, SceneClient

SERVES = {SceneClient: "scene_server", NNClient: "nn_server"}


def _op_methods(cls: type) -> set[str]:
    """The public methods the typed classes add to Client (Client's own methods are not ops, except ping)."""
    names: set[str] = set()
    for klass in cls.__mro__:
        if klass is Client or not issubclass(klass, Client):
            continue
        names |= {n for n, v in vars(klass).items() if callable(v) and not n.startswith("_")}
    return names


@pytest.mark.parametrize("cls", [SceneClient, NNClient], ids=lambda c: c.__name__)
def test_every_op_of_the_table_has_exactly_one_method(cls):
    ops = {op for op, info in OPS.items() if info.service in ("*", SERVES[cls])}
    methods = _op_methods(cls)
    assert ops - methods == set(), f"ops without a {cls.__name__} method (add one to protocol/typed.py)"
    assert methods - ops == set(), f"{cls.__name__} methods that are no op of protocol/ops.py"
    # every op of the table belongs to one of the two typed clients
    assert set(OPS) == _op_methods(SceneClient) | _op_methods(NNClient)


class _Recording:
    """Records what a typed method hands to Client.call instead of sending it."""

    def call(self, op, args=None, buffers=None, **kw):
        self.sent = (op, args, buffers, kw)
        return {"op": op}, {}


class RecScene(_Recording, SceneClient):
    pass


class RecNN(_Recording, NNClient):
    pass


def _placeholder(name: str):
    return np.zeros((2, 2)) if name in ("xyz", "uv", "image", "rgba") else "x"


@pytest.mark.parametrize("cls", [RecScene, RecNN], ids=lambda c: c.__name__)
def test_each_method_sends_its_own_op_with_the_op_tables_deadline(cls):
    c = cls("tcp://127.0.0.1:1")
    try:
        for name in sorted(_op_methods(cls)):
            fn = getattr(c, name)
            sig = inspect.signature(fn)
            required = {
                p.name: _placeholder(p.name)
                for p in sig.parameters.values()
                if p.kind is p.KEYWORD_ONLY and p.default is p.empty
            }
            out = fn(**required)
            op, args, buffers, kw = c.sent
            assert op == name
            assert kw == {"timeout_s": 1.0 if name == "ping" else None, "retries": None, "wait_busy_s": 0.0}
            assert set(args) | set(buffers or {}) == set(required), name
            assert out == ({"op": op}, {}) or out == {"op": op}, name
            fn(**required, timeout_s=7.5, retries=1, wait_busy_s=3.0)
            assert c.sent[3] == {"timeout_s": 7.5, "retries": 1, "wait_busy_s": 3.0}
    finally:
        c.close()


def _header(sent) -> bytes:
    op, args, buffers, _ = sent
    return E.encode_request(op, "id-1", args, buffers)[0]


def _same_bytes(sent, op: str, args: dict, buffers: dict | None = None) -> None:
    assert _header(sent) == E.encode_request(op, "id-1", args, buffers)[0]


K = [[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]
R = np.eye(3).tolist()
T = [0.0, 0.0, 0.5]


def test_the_migrated_calls_send_the_bytes_of_the_hand_built_ones():
    """The args dicts of the call sites migrated to the typed clients, as they were built by hand before."""
    s, n = RecScene("tcp://127.0.0.1:1"), RecNN("tcp://127.0.0.1:1")
    kp = {"sha256": "abc", "keypoints": []}
    # clients/stream.py
    s.feed(action="start", nn="tcp://nn:5556", name="ep")
    _same_bytes(s.sent, "feed", {"action": "start", "nn": "tcp://nn:5556", "name": "ep"})
    s.feed(action="status")
    _same_bytes(s.sent, "feed", {"action": "status"})
    n.train_start(
        source="stream", job={"kind": "view"}, ring_capacity=2048, min_fill=32, lease_timeout_s=5.0,
        minutes=1.5, frames=40, backgrounds="/bg",
    )  # fmt: skip
    _same_bytes(
        n.sent,
        "train_start",
        {"source": "stream", "job": {"kind": "view"}, "ring_capacity": 2048, "min_fill": 32,
         "lease_timeout_s": 5.0, "minutes": 1.5, "frames": 40, "backgrounds": "/bg"},
    )  # fmt: skip
    n.train_start(source="stream", job={}, ring_capacity=8, min_fill=2, lease_timeout_s=5.0, minutes=9.0)
    assert list(n.sent[1]) == ["source", "job", "ring_capacity", "min_fill", "lease_timeout_s", "minutes"]
    n.load(config={"kind": "two_stage"})
    _same_bytes(n.sent, "load", {"config": {"kind": "two_stage"}})
    n.save(path="/runs/m.pt")
    _same_bytes(n.sent, "save", {"path": "/runs/m.pt"})
    n.train_status()
    _same_bytes(n.sent, "train_status", {})
    # clients/cmd_demo.py
    n.train_start(source="pool", pool="/p", minutes=2.0, threads=2, backgrounds=None)
    _same_bytes(n.sent, "train_start", {"source": "pool", "pool": "/p", "minutes": 2.0, "threads": 2})
    s.seed(mesh_id="m", method="fps", n=8, seed=0, out="/o/k.json")
    _same_bytes(s.sent, "seed", {"mesh_id": "m", "method": "fps", "n": 8, "seed": 0, "out": "/o/k.json"})
    s.load_mesh(path="/m.ply", units="auto")
    _same_bytes(s.sent, "load_mesh", {"path": "/m.ply", "units": "auto"})
    # clients/cmd_pool.py
    base = {"keypoints": kp, "config": {"a": 1}, "seed": 3, "out": "/pool", "n_views": 128}
    s.render_pool(**base, mesh_id="m", shards=[0, 1])
    _same_bytes(s.sent, "render_pool", {**base, "mesh_id": "m", "shards": [0, 1]})
    # clients/annotate/session.py (its pose args: mesh_id, K, R, t)
    pose = {"mesh_id": "m", "K": K, "R": R, "t": T}
    s.render(**pose, width=64, height=48, options={"antialias": True})
    _same_bytes(s.sent, "render", {**pose, "width": 64, "height": 48, "options": {"antialias": True}})
    s.project(**pose, width=64, height=48, points=[[0.0, 0.0, 0.0]])
    _same_bytes(s.sent, "project", {**pose, "width": 64, "height": 48, "points": [[0.0, 0.0, 0.0]]})
    s.raycast(**pose, uv=[1.0, 2.0])
    _same_bytes(s.sent, "raycast", {**pose, "uv": [1.0, 2.0]})
    s.seed(mesh_id="m", method="orb", n=4, seed=1, views=24, min_spacing_m=0.01)
    _same_bytes(
        s.sent,
        "seed",
        {"mesh_id": "m", "method": "orb", "n": 4, "seed": 1, "views": 24, "min_spacing_m": 0.01},
    )
    # clients/predictor.py: solve_pnp ({**spec.args(), "K"}) and predict (nn_args first)
    from keyloc.convert.estimate import PnPSpec

    xyz, uv, cov = np.zeros((4, 3)), np.zeros((4, 2)), np.tile(np.eye(2), (4, 1, 1))
    for spec in (PnPSpec(), PnPSpec.parse("ransac+epnp_iterative+lm", 5.0)):
        s.solve_pnp(**spec.args(), K=K, xyz=xyz, uv=uv, cov=cov)
        _same_bytes(s.sent, "solve_pnp", {**spec.args(), "K": K}, {"xyz": xyz, "uv": uv, "cov": cov})
    img = np.zeros((8, 8, 3), np.uint8)
    n.predict(
        image=img, decoder="dark", t=20, box=[1.0, 2.0, 3.0, 4.0], method="moments", keypoints_sha256="k"
    )
    _same_bytes(
        n.sent,
        "predict",
        {
            "decoder": "dark",
            "t": 20,
            "box": [1.0, 2.0, 3.0, 4.0],
            "method": "moments",
            "keypoints_sha256": "k",
        },
        {"image": img},
    )
    # scene_server/feeder.py: lease, and a pool view's train_frame (kind "view")
    n.lease(worker="w", n=8, info={"pid": 1})
    _same_bytes(n.sent, "lease", {"worker": "w", "n": 8, "info": {"pid": 1}})
    from scene_server.feeder import frame_request, view_frame_args

    view = SimpleNamespace(
        index=3, origin=(1, 2), image_size=(64, 48), K=np.array(K), R=np.eye(3), t=np.array(T),
        uv=np.zeros((2, 2)), z=np.ones(2), vis=[3, 0], box=(0.0, 1.0, 2.0, 3.0), px_count=5,
        rgba=np.zeros((4, 4, 4), np.uint8),
    )  # fmt: skip
    args, buffers = view_frame_args(view, {"job_id": "j", "keypoints_sha256": "k"}, "w", "L")
    n.train_frame(**args, **buffers)
    _same_bytes(n.sent, "train_frame", args, buffers)
    # kind "frame": the same args and buffers; only the order of the keys in the header differs
    args, buffers = frame_request(
        "j:3", K, np.zeros((2, 2)), [3, 3], img, np.zeros((2, 2)), np.ones(2, bool),
        {"model_config": {"name": "hourglass"}, "index": 3, "worker": "w", "lease": "L", "keypoints_sha256": "k"},
    )  # fmt: skip
    n.train_frame(**args, **buffers)
    assert n.sent[1] == args and list(n.sent[2]) == list(buffers) == ["image", "prior_uv", "prior_valid"]
    s.close()
    n.close()


def test_none_is_omitted_and_arrays_travel_as_buffers():
    s = RecScene("tcp://127.0.0.1:1")
    uv = np.zeros((3, 2))
    s.raycast(mesh_id="m", K=K, R=R, t=T, uv=uv)
    assert "uv" not in s.sent[1] and s.sent[2]["uv"] is uv
    pts = np.zeros((3, 3))
    s.project(K=K, R=R, t=T, width=4, height=4, points=pts, mesh_id=None, tol_m=None)
    assert list(s.sent[1]) == ["K", "R", "t", "width", "height"] and s.sent[2]["points"] is pts
    s.score(R_est=np.zeros((1, 3, 3)), t_est=[[0, 0, 1]], R_gt=np.zeros((1, 3, 3)), t_gt=[[0, 0, 1]])
    assert set(s.sent[1]) == {"t_est", "t_gt"} and set(s.sent[2]) == {"R_est", "R_gt"}
    # render_pool: symmetries null (none) differs from absent (the mesh's sidecar)
    s.render_pool(mesh_id="m", keypoints={}, start=0, stop=2)
    assert "symmetries" not in s.sent[1]
    s.render_pool(mesh_id="m", keypoints={}, symmetries=None)
    assert json.loads(_header(s.sent))["args"]["symmetries"] is None
    assert repr(OMIT) == "OMIT"
    s.close()


# ---------------------------------------------------------------------------------------------- real services


@pytest.fixture(scope="module")
def box_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("typed") / "box.obj"
    textured_box().export(p)
    return p


def test_scene_client_round_trips_on_a_real_scene_service(scene_service, box_path):
    with SceneClient(scene_service, name="test-typed") as c:
        assert c.ping()["service"] == "scene_server"
        assert c.info()["service"] == "scene_server"
        a = np.arange(6.0).reshape(2, 3)
        res, bufs = c.echo({"a": a}, x=1)
        assert res["args"] == {"x": 1} and np.array_equal(bufs["a"], a) and "a" in res["sha256"]
        mesh = c.load_mesh(path=box_path, units="m")
        pose = {"mesh_id": mesh["mesh_id"], "K": K_ASYM.tolist(), "R": R, "t": [0.0, 0.0, 0.7]}
        res, bufs = c.render(**pose, width=640, height=480, options={"rgb": False})
        assert bufs["depth"].shape == (480, 640) and res["mask_pixels"] > 0 and "rgb" not in bufs
        res, bufs = c.project(**pose, width=640, height=480, points=np.array([[0.0, 0.0, -0.05]]))
        assert res["n"] == 1 and bufs["vis"][0] == 3
        uv = bufs["uv"][0].tolist()
        res, _ = c.raycast(**pose, uv=uv)
        assert res["hit"] and np.allclose(res["xyz"], [0.0, 0.0, -0.05], atol=1e-6)
        with pytest.raises(RemoteError) as e:
            c.render(**{**pose, "mesh_id": "nope"}, width=8, height=8)
        assert e.value.code == "bad_request"


def test_nn_client_round_trips_on_a_real_nn_service(nn_service):
    with NNClient(nn_service, name="test-typed") as c:
        assert c.ping(timeout_s=5.0)["service"] == "nn_server"
        assert "model" in c.info(timeout_s=5.0)
        assert "step" in c.train_status(timeout_s=10.0)
        res, bufs = c.echo({"v": np.ones(3, np.float32)}, hash=False)
        assert res["sha256"] == {} and bufs["v"].dtype == np.float32
        with pytest.raises(RemoteError) as e:  # no model yet (not_ready), or a .tmp path (bad_request)
            c.save(path="/nonexistent-dir/x.pt.tmp")
        assert e.value.code in ("bad_request", "not_ready")
