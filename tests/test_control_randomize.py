"""The randomization sampler: per-frame seeding, recorded values, in-view placement, backgrounds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from keyloc.control import backgrounds as B
from keyloc.control.randomize import FrameParams, RandomizationConfig, sample_frame


def _cfg(**kw) -> RandomizationConfig:
    base = dict(object_center_m=(0.01, -0.02, 0.03), object_radius_m=0.05)
    base.update(kw)
    return RandomizationConfig(**base)


def test_frame_depends_on_seed_and_index_only():
    cfg = _cfg()
    a = [sample_frame(cfg, 3, i).to_json() for i in (5, 1, 9)]
    b = [sample_frame(cfg, 3, i).to_json() for i in (9, 1, 5)][::-1]
    assert a == b
    assert sample_frame(cfg, 3, 5).to_json() != sample_frame(cfg, 4, 5).to_json()


def test_record_is_json_and_rebuilds_the_frame():
    cfg = _cfg(occluder_probability=1.0, n_distractors_range=(2, 2), focal_jitter=0.1, principal_jitter_px=4)
    p = sample_frame(cfg, 0, 0)
    d = json.loads(json.dumps(p.to_json()))
    assert FrameParams.from_json(d).to_json() == p.to_json()
    assert [e["role"] for e in d["extras"]].count("occluder") == 1
    back = RandomizationConfig.from_json(json.loads(json.dumps(cfg.to_json())))
    assert back == cfg


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="rotation_mode"):
        _cfg(rotation_mode="tumble")
    with pytest.raises(ValueError, match="background_dir"):
        _cfg(background_mode="photos")
    with pytest.raises(ValueError, match="distance_range_diameters"):
        _cfg(distance_range_diameters=(5.0, 2.0))


@pytest.mark.parametrize("mode", ["so3", "bounds", "upright"])
def test_rotations_are_proper_and_object_stays_in_view(mode):
    cfg = _cfg(rotation_mode=mode, max_truncation=0.0, focal_jitter=0.2)
    c = np.asarray(cfg.object_center_m)
    for i in range(100):
        p = sample_frame(cfg, 1, i)
        R, t = p.pose()
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        X = R @ c + t
        assert np.linalg.norm(X) == pytest.approx(p.distance_m)
        K = p.K_array()
        uv = (K @ X)[:2] / X[2]
        # the whole bounding sphere projects inside the image
        r_px = K[0, 0] * np.tan(np.arcsin(cfg.object_radius_m / p.distance_m))
        assert r_px - 1e-6 <= uv[0] <= cfg.width - 1 - r_px + 1e-6
        assert r_px - 1e-6 <= uv[1] <= cfg.height - 1 - r_px + 1e-6


def test_upright_keeps_the_up_axis_up_in_the_image():
    cfg = _cfg(rotation_mode="upright", up_axis=(0.0, 0.0, 1.0), upright_roll_range_deg=(0.0, 0.0))
    for i in range(50):
        R, _ = sample_frame(cfg, 2, i).pose()
        up_cam = R @ np.array([0.0, 0.0, 1.0])
        assert up_cam[1] < 0 and abs(up_cam[0]) < 1e-9  # image up is -y; no roll: no sideways tilt


def test_so3_rotations_are_uniform():
    cfg = _cfg()
    z = np.array([sample_frame(cfg, 0, i).pose()[0][:, 2] for i in range(2000)])
    # the image of a fixed axis under uniform rotations is uniform on the sphere: mean ~0, E[z^2] = 1/3
    assert np.abs(z.mean(axis=0)).max() < 0.05
    assert np.abs((z**2).mean(axis=0) - 1 / 3).max() < 0.03


def test_procedural_backgrounds_are_reproducible_from_their_record():
    rng = np.random.default_rng(0)
    for kind in ("solid", "gradient", "noise", "texture"):
        params = B.sample_procedural_params(kind, rng)
        a = B.procedural(kind, 5, params, 64, 48)
        b = B.procedural(kind, 5, json.loads(json.dumps(params)), 64, 48)
        assert a.shape == (48, 64, 3) and a.dtype == np.uint8 and np.array_equal(a, b)
    assert len(np.unique(B.procedural("noise", 1, B.sample_procedural_params("noise", rng), 64, 48))) > 20


def test_photo_backgrounds_sample_folders_evenly(shared_data):
    root = shared_data / "backgrounds"
    if not root.exists():
        pytest.skip("backgrounds absent")
    groups = B.list_photo_groups(str(root))
    assert sum(len(g) for g in groups) >= 300 and len(groups) >= 3
    cfg = _cfg(background_mode="photos", background_dir=str(root), width=200, height=150)
    folders = {}
    for i in range(150):
        bg = sample_frame(cfg, 0, i).background
        folders.setdefault(bg.path.rsplit("/", 1)[0], 0)
        folders[bg.path.rsplit("/", 1)[0]] += 1
        if i < 5:
            img = B.render_background(bg, 200, 150, str(root))
            assert img.shape == (150, 200, 3)
    assert len(folders) >= len(groups) - 1
    assert max(folders.values()) < 150 * 3 / len(groups)


def test_render_workers_never_import_torch():
    # torch's compiler stack crashes when imported into a process that has Mesa's LLVM loaded (seen in
    # bench/stream.py), and torch's threads would compete with llvmpipe: workers must stay torch-free
    import subprocess
    import sys

    code = (
        "import sys, keyloc.control.generate as g, keyloc.control.groundtruth, clients.stream, "
        "keyloc.render.renderer, keyloc.formats.bop_writer, keyloc.formats.bop_reader; "
        "sys.exit(1 if 'torch' in sys.modules else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:] or "torch was imported"


def test_a_smaller_image_scales_the_default_camera(tmp_path):
    from keyloc.control.generate import config_from_file

    cfg = config_from_file(None, width=320, height=240)
    assert (cfg.fx, cfg.fy) == pytest.approx((572.4114 / 2, 573.57043 / 2))
    assert (cfg.cx, cfg.cy) == pytest.approx(((325.2611 + 0.5) / 2 - 0.5, (242.04899 + 0.5) / 2 - 0.5))
    f = tmp_path / "cfg.json"
    f.write_text(json.dumps({"fx": 100.0, "fy": 100.0, "cx": 50.0, "cy": 40.0}))
    cfg = config_from_file(f, width=320, height=240)
    assert (cfg.fx, cfg.cx, cfg.width) == (100.0, 50.0, 320)  # the file's own intrinsics are kept
