"""The view pool (Control: render once, composite many): windowed renders, ground truth, determinism, the format
on disk, resume after kill -9, and bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from keyloc.assets import default_object_path
from tests.conftest import REPO


@pytest.fixture(scope="module")
def obj():
    from keyloc.control.randomize import RandomizationConfig, for_mesh
    from keyloc.mesh import load_mesh

    lm = load_mesh(default_object_path(), "m")
    cfg = for_mesh(
        RandomizationConfig(
            width=640,
            height=480,
            fx=615.0,
            fy=615.0,
            cx=319.5,
            cy=239.5,
            distance_range_m=(0.25, 0.4),
            rotation_mode="upright",
            max_truncation=0.3,
        ),
        lm.mesh,
    )
    kp = np.asarray(lm.mesh.vertices, np.float64)[::9]  # 16 surface points, corners among them
    return lm, cfg, kp


@pytest.fixture(scope="module")
def rendered(obj):
    """20 pool views and the full 640x480 render of the same frame (the object alone, the frame's lights)."""
    from keyloc.control.groundtruth import frame_lights
    from keyloc.control.pool import ViewRenderer
    from keyloc.control.randomize import sample_frame
    from keyloc.render.renderer import Renderer, SceneObject

    lm, cfg, kp = obj
    vr = ViewRenderer(lm.mesh, kp, cfg, seed=7)
    out = []
    with Renderer(640, 480) as full:
        for i in range(20):
            p = sample_frame(cfg, 7, i)
            R, t = p.pose()
            f = full.render(
                [SceneObject(lm.mesh, R, t)], p.K_array(), lights=frame_lights(p), ambient=tuple(p.ambient)
            )
            out.append((vr.view(i), f, p))
    vr.close()
    return out


def _overlap(view, full):
    x0, y0 = view.origin
    h, w = view.rgba.shape[:2]
    xa, ya, xb, yb = max(0, x0), max(0, y0), min(640, x0 + w), min(480, y0 + h)
    patch = view.rgba[ya - y0 : yb - y0, xa - x0 : xb - x0]
    return patch, full.rgb[ya:yb, xa:xb], full.depth[ya:yb, xa:xb]


def test_a_windowed_view_has_the_pixels_of_the_full_render(rendered):
    # Measured on Mesa llvmpipe (20 views, 400k object pixels): on its 64-px tile grid a window reproduces the
    # full render except about 1 pixel in 2,000 at one grey level (its per-tile rounding), a few pixels on an
    # edge between two faces that take the other face's colour, and about one silhouette pixel in ten views.
    n_px = n_diff = n_far = n_mask_diff = 0
    for view, full, _ in rendered:
        patch, rgb, depth = _overlap(view, full)
        mask = patch[..., 3] > 0
        n_mask_diff += int((mask != (depth > 0)).sum())
        both = mask & (depth > 0)
        d = np.abs(patch[..., :3].astype(int) - rgb.astype(int)).max(axis=-1)[both]
        n_px += int(both.sum())
        n_diff += int((d > 0).sum())
        n_far += int((d > 1).sum())
    print(
        f"{n_diff} of {n_px} pixels differ, {n_far} by more than one level; {n_mask_diff} silhouette pixels"
    )
    assert n_diff / n_px < 2e-3
    assert n_far / n_px < 1e-4
    assert n_mask_diff <= 5


def test_a_view_patch_is_premultiplied_and_cut_tight_to_its_silhouette(rendered):
    for view, _, _ in rendered:
        a = view.rgba[..., 3]
        assert set(np.unique(a)) <= {0, 255}
        assert np.all(view.rgba[..., :3][a == 0] == 0)
        for axis in (0, 1):  # every border row and column holds silhouette pixels
            assert (a > 0).any(axis=axis)[[0, -1]].all()
        assert view.px_count == int((a > 0).sum())
        x0, y0 = view.origin
        h, w = a.shape
        assert view.box.tolist() == [x0, y0, x0 + w - 1, y0 + h - 1]


def test_view_keypoints_are_the_pinhole_projection_and_the_full_frames_visibility(rendered, obj):
    from keyloc.control.groundtruth import keypoint_ground_truth
    from keyloc.render.renderer import SceneObject

    lm, _, kp = obj
    for view, full, p in rendered:
        R, t = p.pose()
        K = p.K_array()
        X = kp @ R.T + t
        uv = X[:, :2] / X[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        assert np.abs(view.uv - uv).max() < 1e-9
        assert np.abs(view.z - X[:, 2]).max() < 1e-12
        _, _, vis = keypoint_ground_truth(kp, R, t, K, [SceneObject(lm.mesh, R, t)], full.instance, 0)
        assert np.array_equal(view.vis, vis)


def test_a_view_depends_on_its_seed_and_index_only(obj):
    from keyloc.control.pool import ViewRenderer
    from keyloc.formats.pool import encode_rgba

    lm, cfg, kp = obj
    a, b = ViewRenderer(lm.mesh, kp, cfg, seed=3), ViewRenderer(lm.mesh, kp, cfg, seed=3)
    for i in (5, 0, 2):  # another order in the second renderer
        va = a.view(i)
        vb = b.view(i)
        assert encode_rgba(va.rgba) == encode_rgba(vb.rgba) and va.record() == vb.record()
    assert encode_rgba(a.view(1).rgba) != encode_rgba(ViewRenderer(lm.mesh, kp, cfg, seed=4).view(1).rgba)


def _kp_file(tmp_path, lm, kp):
    from tests._control_common import write_keypoints

    return write_keypoints(tmp_path / "kp.json", lm, kp)


def _pool_cmd(out, kp_path, n, extra=()):
    return [
        sys.executable, "-m", "clients.cmd_pool", "--mesh", str(default_object_path()), "--units", "m",
        "--keypoints", str(kp_path), "-n", str(n), "--out", str(out), "--seed", "5", "--width", "320",
        "--height", "240", "--workers", "1", "--no-progress", *extra,
    ]  # fmt: skip


def _pool_bytes(root):
    files = sorted(p for p in (root / "shards").iterdir())
    return {p.name: p.read_bytes() for p in files}


def test_a_pool_killed_mid_way_resumes_to_the_same_bytes(tmp_path, obj):
    from keyloc.formats.pool import Pool

    lm, _, kp = obj
    kp_path = _kp_file(tmp_path, lm, kp)
    env = {**os.environ, "KEYLOC_EXIT_WITH_PARENT": "1"}
    ref = tmp_path / "ref"
    subprocess.run(
        _pool_cmd(ref, kp_path, 200), cwd=REPO, env=env, check=True, capture_output=True, timeout=300
    )
    broken = tmp_path / "broken"
    proc = subprocess.Popen(_pool_cmd(broken, kp_path, 200), cwd=REPO, env=env, start_new_session=True)
    deadline = time.monotonic() + 120
    while not list((broken / "shards").glob("*.json")) if (broken / "shards").exists() else True:
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = len(list((broken / "shards").glob("*.json")))
    assert 1 <= finished < 4, "kill -9 came too late to test a resume"
    subprocess.run(
        _pool_cmd(broken, kp_path, 200), cwd=REPO, env=env, check=True, capture_output=True, timeout=300
    )
    assert _pool_bytes(broken) == _pool_bytes(ref)
    assert not [p for p in (broken / "shards").iterdir() if p.name.endswith(".tmp")]
    pool = Pool(broken, keypoints_sha256=json.loads(kp_path.read_text())["sha256"])
    assert len(pool) == 200 and sorted(pool.indices.tolist()) == list(range(200))
    assert pool.view(17).rgba.shape[2] == 4
    assert oct(os.stat(broken / "manifest.json").st_mode & 0o777) in ("0o644", "0o664")  # others may read it


def test_a_pool_refuses_another_keypoint_set_and_another_format(tmp_path, obj):
    from keyloc.formats.pool import Pool, PoolError

    lm, _, kp = obj
    kp_path = _kp_file(tmp_path, lm, kp)
    out = tmp_path / "pool"
    subprocess.run(_pool_cmd(out, kp_path, 10), cwd=REPO, check=True, capture_output=True, timeout=300)
    with pytest.raises(PoolError, match="made for keypoint set"):
        Pool(out, keypoints_sha256="0" * 64)
    m = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({**m, "version": 99}))
    with pytest.raises(PoolError, match="version 99 is not supported"):
        Pool(out)
    (out / "manifest.json").write_text(json.dumps({**m, "format": "something.else"}))
    with pytest.raises(PoolError, match="not 'keyloc.pool'"):
        Pool(out)


def test_keyloc_pool_into_a_folder_of_another_pool_is_one_clear_line(tmp_path, obj):
    lm, _, kp = obj
    kp_path = _kp_file(tmp_path, lm, kp)
    out = tmp_path / "pool"
    subprocess.run(_pool_cmd(out, kp_path, 10), cwd=REPO, check=True, capture_output=True, timeout=300)
    cmd = _pool_cmd(out, kp_path, 10)
    cmd[cmd.index("--seed") + 1] = "6"
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith("keyloc pool: error:") and "another pool" in lines[-1] and "seed" in lines[-1]
    assert "Traceback" not in r.stderr
