"""Several scene services writing one pool folder at once (`keyloc pool --workers 2`, or `--scene EP EP`): the
pool is created once whatever the timing, no service refuses the other's half-made pool or deletes its files in
flight, and the folder holds the same bytes as one service's."""

from __future__ import annotations

import hashlib
import json
import threading

import numpy as np
import pytest

CONFIG = {
    "width": 320, "height": 240, "fx": 286.2, "fy": 286.8, "cx": 159.6, "cy": 119.5,
    "distance_range_m": [0.25, 0.4], "rotation_mode": "upright", "max_truncation": 0.3,
}  # fmt: skip


@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory):
    """Two scene services with a ball loaded and their view renderers made (so that a call on a new folder goes
    straight to the pool's files), and the keypoint set's JSON. The ball's 2,562 vertices all lie on its hull,
    which the manifest lists: writing the pool's files takes about 10 ms, as for the LM-O duck, so calls that
    arrive together meet while the pool is half made."""
    import trimesh

    from keyloc.mesh import load_mesh
    from protocol.typed import SceneClient
    from tests._control_common import write_keypoints
    from tests.conftest import _stop, start_service

    d = tmp_path_factory.mktemp("ball")
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.04)
    ball.visual = trimesh.visual.ColorVisuals(
        ball, vertex_colors=np.tile([200, 150, 90, 255], (len(ball.vertices), 1))
    )
    ball.export(d / "ball.ply")
    lm = load_mesh(d / "ball.ply", "m")
    kp_json = json.loads(write_keypoints(d / "kp.json", lm, np.asarray(lm.mesh.vertices)[::160]).read_text())
    procs = [start_service("scene_server") for _ in range(2)]
    clients = [SceneClient(sp.endpoint, name="test-pool-workers") for sp in procs]
    try:
        mesh_ids = []
        for c in clients:
            mesh_ids.append(c.load_mesh(path=str(d / "ball.ply"), units="m", timeout_s=120)["mesh_id"])
            c.render_pool(
                mesh_id=mesh_ids[-1], keypoints=kp_json, config=CONFIG, seed=5, start=0, timeout_s=120
            )
        yield clients, mesh_ids, kp_json, d
    finally:
        for c in clients:
            c.close()
        for sp in procs:
            _stop(sp)


def _files(root) -> dict[str, str]:
    """sha256 of every file under root, by relative path."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _at_once(calls) -> list:
    """Run the calls in threads released together; returns their results or exceptions, in order."""
    gate = threading.Barrier(len(calls))
    out: list = [None] * len(calls)

    def run(i, f):
        gate.wait()
        try:
            out[i] = f()
        except Exception as e:  # noqa: BLE001 - reported by the test
            out[i] = e

    threads = [threading.Thread(target=run, args=(i, f)) for i, f in enumerate(calls)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return out


def _call(client, mesh_id, kp_json, out, n_views, shards):
    return lambda: client.render_pool(
        mesh_id=mesh_id, keypoints=kp_json, config=CONFIG, seed=5, out=str(out), n_views=n_views,
        shards=shards, timeout_s=120,
    )[0]  # fmt: skip


def _in_turn(calls):
    return lambda: [f() for f in calls]


def _ref_pool(two_scenes):
    """The 130-view pool (3 shards) of one service alone, made once."""
    clients, mesh_ids, kp_json, d = two_scenes
    ref = d / "ref"
    if not (ref / "manifest.json").exists():
        r = _call(clients[0], mesh_ids[0], kp_json, ref, 130, [0, 1, 2])()
        assert r["shards"] == 3 and r["views"] == 130
    return ref


def test_two_services_creating_one_new_pool_at_once_both_succeed_with_one_pools_bytes(two_scenes, tmp_path):
    clients, mesh_ids, kp_json, _ = two_scenes
    ref = tmp_path / "ref"
    _call(clients[0], mesh_ids[0], kp_json, ref, 128, [])()
    want = _files(ref)
    assert set(want) == {"manifest.json", "keypoints.json"}
    failures = []
    for k in range(25):  # `shards: []` creates the pool and renders nothing: the calls meet at its creation
        out = tmp_path / f"new{k}" / "pool"
        res = _at_once([_call(c, m, kp_json, out, 128, []) for c, m in zip(clients, mesh_ids)])
        failures += [f"run {k}: {r}" for r in res if isinstance(r, Exception)]
        if not isinstance(res[0], Exception) and not isinstance(res[1], Exception):
            assert _files(out) == want, k
    assert not failures, "\n".join(failures)


def test_two_services_rendering_one_new_pool_at_once_give_one_services_bytes(two_scenes, tmp_path):
    clients, mesh_ids, kp_json, d = two_scenes
    ref = _ref_pool(two_scenes)
    out = tmp_path / "new"
    # each renders its own shards; the other keeps calling on the same folder meanwhile (each call creates or
    # checks the pool and clears stale temporaries, never the other's files in flight)
    res = _at_once(
        [
            _call(clients[0], mesh_ids[0], kp_json, out, 130, [0, 2]),
            _in_turn([_call(clients[1], mesh_ids[1], kp_json, out, 130, s) for s in [[], [1]] + [[]] * 20]),
        ]
    )
    assert not [r for r in res if isinstance(r, Exception)], res
    assert res[0]["shards"] == 2 and res[1][1]["shards"] == 1
    assert _files(out) == _files(ref)


def test_keyloc_pool_with_two_workers_on_a_new_folder_gives_one_services_bytes(two_scenes, tmp_path):
    import subprocess
    import sys

    from tests.conftest import REPO

    _, _, _, d = two_scenes
    ref = _ref_pool(two_scenes)
    (tmp_path / "config.json").write_text(json.dumps(CONFIG))
    out = tmp_path / "new" / "pool"
    cmd = [
        sys.executable, "-m", "clients.cmd_pool", "--mesh", str(d / "ball.ply"), "--units", "m",
        "--keypoints", str(d / "kp.json"), "-n", "130", "--out", str(out), "--seed", "5",
        "--config", str(tmp_path / "config.json"), "--workers", "2", "--no-progress",
    ]  # fmt: skip
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _files(out) == _files(ref)


def test_a_shard_write_survives_another_writer_clearing_its_temporary(tmp_path, monkeypatch):
    import os

    from keyloc.formats import pool as P

    real_replace, cleared = os.replace, []

    def replace(src, dst):  # another service's call clears the shard folder's temporaries just now
        if not cleared and str(src).endswith(".tmp"):
            cleared.append(P.clear_temporaries(tmp_path))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    rgba = np.zeros((3, 4, 4), np.uint8)
    rgba[1, 1:3] = (200, 100, 50, 255)
    z3, z1 = np.zeros(3), np.zeros(1)
    view = P.PoolView(
        0, rgba, (5, 6), (64, 48), np.eye(3), np.eye(3), z3, np.zeros((1, 2)), z1 + 1, z1, z3, 2
    )
    P.write_shard(tmp_path, 0, [view])
    assert cleared == [1] and P.finished_shards(tmp_path) == {0}
    rec = json.loads((tmp_path / "shards" / "000000.json").read_text())["views"][0]
    png = (tmp_path / "shards" / "000000.bin").read_bytes()[rec["offset"] : rec["offset"] + rec["length"]]
    assert np.array_equal(P.decode_rgba(png, (4, 3)), rgba)
