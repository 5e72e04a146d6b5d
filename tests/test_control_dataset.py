"""keyloc generate datasets: read back exactly, deterministic for any worker count, resumable after kill -9."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from _control_common import small_config, write_object

from keyloc.control.generate import GenerateError, generate
from keyloc.control.randomize import for_mesh, sample_frame
from keyloc.formats.bop_reader import Dataset
from keyloc.formats.bop_writer import RECORDS_DIR
from keyloc.mesh import load_mesh

REPO = Path(__file__).resolve().parents[1]
N = 8
SEED = 7


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dsobj")
    mesh_path, kp_path, xyz = write_object(tmp)
    cfg_path = tmp / "config.json"
    cfg = small_config()
    d = cfg.to_json()
    cfg_path.write_text(json.dumps(d))
    return {"mesh": mesh_path, "kp": kp_path, "xyz": xyz, "config": cfg, "config_path": cfg_path, "tmp": tmp}


@pytest.fixture(scope="module")
def reference(inputs):
    """The uninterrupted single-worker dataset."""
    out = inputs["tmp"] / "ref"
    generate(
        inputs["mesh"],
        inputs["kp"],
        N,
        out,
        seed=SEED,
        workers=1,
        config=inputs["config"],
        units="m",
        progress=False,
    )
    return out


def test_read_back_gives_the_sampled_poses_keypoints_and_images(inputs, reference):
    ds = Dataset(reference)
    assert ds.is_keyloc and ds.split == "train" and len(ds) == N
    lm = load_mesh(inputs["mesh"], "m")
    cfg = for_mesh(inputs["config"], lm.mesh)
    for scene_id, im_id in ds.frames():
        f = ds.frame(scene_id, im_id)
        p = sample_frame(cfg, SEED, scene_id * 1000 + im_id)
        R, t = p.pose()
        inst = f.instances[0]
        assert np.abs(inst.t - t).max() < 1e-6
        assert np.abs(inst.R - R).max() < 1e-9
        assert np.abs(f.K - p.K_array()).max() < 1e-9
        Rp, tp = p.prior_pose()
        assert np.abs(inst.prior_t - tp).max() < 1e-6 and np.abs(inst.prior_R - Rp).max() < 1e-9
        # keypoints: the projection of the stored keypoints with the stored pose
        kp_xyz = ds.keypoints_xyz(1)
        X = kp_xyz @ inst.R.T + inst.t
        uv = (X @ f.K.T)[:, :2] / X[:, 2:3]
        assert np.abs(inst.uv - uv).max() < 1e-6
        assert np.abs(inst.z_m - X[:, 2]).max() < 1e-9
        # masks and depth: full mask contains the visible one; depth within its 0.1 mm quantum on the object
        mask, visib = ds.load_mask(f, 0), ds.load_mask(f, 0, visible=True)
        x, y, w, h = inst.bbox_obj
        if x > 0 and y > 0 and x + w < 319 and y + h < 239:
            assert mask.sum() == inst.px_count_all
        else:  # truncated: px_count_all also counts the part outside the image
            assert inst.px_count_all >= mask.sum()
        assert visib.sum() == inst.px_count_visib and not (visib & ~mask).any()
        depth = ds.load_depth(f)
        on = visib & (depth > 0)
        zs = X[:, 2]
        assert depth[on].min() > zs.min() - 0.2 and depth[on].max() < zs.max() + 0.2
        assert f.randomization["index"] == scene_id * 1000 + im_id
        assert ds.load_rgb(f).shape == (240, 320, 3)


def test_depth_png_holds_tenth_millimetres(inputs, reference):
    ds = Dataset(reference)
    f = ds.frame(0, 0)
    raw = cv2.imread(str(f.depth_path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and f.depth_scale == 0.1
    lm = load_mesh(inputs["mesh"], "m")
    cfg = for_mesh(inputs["config"], lm.mesh)
    p = sample_frame(cfg, SEED, 0)
    from keyloc.control.groundtruth import render_frame
    from keyloc.render.renderer import Renderer

    with Renderer(320, 240) as r:
        gt = render_frame(r, p, lm.mesh, inputs["xyz"])
    expect = np.rint(gt.depth.astype(np.float64) * 10000.0).astype(np.uint16)
    assert np.array_equal(raw, expect)


def test_models_keep_the_input_frame_in_millimetres(inputs, reference):
    import trimesh

    ply = trimesh.load(reference / "models" / "obj_000001.ply", process=False)
    lm = load_mesh(inputs["mesh"], "m")
    assert np.abs(np.asarray(ply.vertices) - np.asarray(lm.mesh.vertices) * 1000.0).max() < 1e-3
    info = json.loads((reference / "models" / "models_info.json").read_text())["1"]
    assert info["keyloc_recentred"] is False
    assert info["min_x"] == pytest.approx(lm.mesh.vertices[:, 0].min() * 1000.0, abs=1e-6)
    assert info["diameter"] == pytest.approx(lm.diameter * 1000.0)


def test_same_dataset_with_two_workers(inputs, reference):
    out = inputs["tmp"] / "two"
    generate(
        inputs["mesh"],
        inputs["kp"],
        N,
        out,
        seed=SEED,
        workers=2,
        config=inputs["config"],
        units="m",
        progress=False,
    )
    assert _files(out) == _files(reference)


def test_resume_after_kill_9_with_another_worker_count(inputs, reference):
    out = inputs["tmp"] / "killed"
    cmd = [
        sys.executable,
        "-m",
        "clients.cmd_generate",
        "--mesh",
        str(inputs["mesh"]),
        "--keypoints",
        str(inputs["kp"]),
        "-n",
        str(N),
        "--out",
        str(out),
        "--seed",
        str(SEED),
        "--workers",
        "2",
        "--units",
        "m",
        "--config",
        str(inputs["config_path"]),
        "--no-progress",
    ]
    proc = subprocess.Popen(
        cmd, cwd=REPO, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    rec_dir = out / "train" / "000000" / RECORDS_DIR
    deadline = time.monotonic() + 90
    try:
        while time.monotonic() < deadline:
            if rec_dir.is_dir() and len(os.listdir(rec_dir)) >= 2:
                break
            assert proc.poll() is None, "generate finished or died before it could be killed"
            time.sleep(0.02)
        else:
            pytest.fail("no frame finished within 90 s")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the run and its worker processes (its own session)
        proc.wait()
    n_before = len(os.listdir(rec_dir))
    assert n_before < N, "the run finished before the kill; the test did not test resuming"
    summary = generate(
        inputs["mesh"],
        inputs["kp"],
        N,
        out,
        seed=SEED,
        workers=1,
        config=inputs["config"],
        units="m",
        progress=False,
    )
    assert summary["resumed_from"] >= 2 and summary["rendered"] == N - summary["resumed_from"]
    assert _files(out) == _files(reference)


def test_extending_with_another_worker_count_matches(inputs, reference):
    out = inputs["tmp"] / "extended"
    generate(
        inputs["mesh"],
        inputs["kp"],
        3,
        out,
        seed=SEED,
        workers=2,
        config=inputs["config"],
        units="m",
        progress=False,
    )
    generate(
        inputs["mesh"],
        inputs["kp"],
        N,
        out,
        seed=SEED,
        workers=1,
        config=inputs["config"],
        units="m",
        progress=False,
    )
    assert _files(out) == _files(reference)


def test_a_different_seed_in_the_same_folder_is_refused(inputs, reference):
    with pytest.raises(GenerateError, match="seed"):
        generate(
            inputs["mesh"],
            inputs["kp"],
            N,
            reference,
            seed=SEED + 1,
            workers=1,
            config=inputs["config"],
            units="m",
            progress=False,
        )


def test_unfinished_frame_is_not_listed(inputs, reference, tmp_path):
    import shutil

    out = tmp_path / "partial"
    shutil.copytree(reference, out)
    # a frame whose images exist but whose record does not (killed between the two): not valid
    (out / "train" / "000000" / RECORDS_DIR / "000005.json").unlink()
    from keyloc.formats.bop_writer import DatasetWriter

    DatasetWriter(out).rebuild_scene(0)
    ds = Dataset(out)
    assert (0, 5) not in ds.frames() and len(ds) == N - 1
    for name in ("scene_gt.json", "scene_kp.json", "scene_gt_info.json", "scene_camera.json"):
        assert "5" not in json.loads((out / "train" / "000000" / name).read_text())


def test_stream_mixes_in_saved_frames_by_seed_and_index(inputs, reference):
    from scene_server.feeder import mix_source, mixed_frame

    mix = mix_source(str(reference), 0.4)
    xyz = inputs["xyz"]
    picks = [mixed_frame(mix, 3, i, 0.4, xyz) for i in range(200)]
    assert [p is None for p in picks] == [mixed_frame(mix, 3, i, 0.4, xyz) is None for i in range(200)]
    n_mixed = sum(p is not None for p in picks)
    assert 50 <= n_mixed <= 110
    ds = Dataset(reference)
    saved = {(s_, i_): ds.frame(s_, i_) for s_, i_ in ds.frames()}
    for p in picks:
        if p is None:
            continue
        K, uv, vis, image, prior_uv, prior_valid, box = p
        f = next(f for f in saved.values() if np.array_equal(uv, f.instances[0].uv))
        assert np.array_equal(vis, f.instances[0].vis) and np.array_equal(K, f.K)
        assert np.array_equal(image, ds.load_rgb(f))
        assert prior_uv is not None and prior_uv.shape == uv.shape and box == f.instances[0].bbox_obj


def _generate(inputs, out, n: int = 1, **kw):
    return generate(
        inputs["mesh"], inputs["kp"], n, out, seed=SEED, workers=1, config=inputs["config"], units="m",
        progress=False, **kw,
    )  # fmt: skip


@pytest.mark.parametrize("umask", [0o022, 0o027], ids=["umask022", "umask027"])
def test_generated_files_get_the_mode_the_umask_gives(inputs, tmp_path, umask):
    old = os.umask(umask)
    try:
        _generate(inputs, tmp_path / "ds")
    finally:
        os.umask(old)
    files = [p for p in (tmp_path / "ds").rglob("*") if p.is_file()]
    assert len(files) > 10
    modes = {oct(p.stat().st_mode & 0o777) for p in files}
    assert modes == {oct(0o666 & ~umask)}  # 0o644 under umask 022, 0o640 under 027


def test_a_non_empty_out_that_is_no_dataset_is_refused(inputs, tmp_path):
    out = tmp_path / "photos"
    out.mkdir()
    (out / "holiday.jpg").write_bytes(b"not ours")
    with pytest.raises(GenerateError, match="not empty"):
        _generate(inputs, out)
    assert sorted(p.name for p in out.iterdir()) == ["holiday.jpg"]


def test_an_empty_existing_out_is_used(inputs, tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    assert _generate(inputs, out)["n_frames"] == 1


def test_an_out_inside_another_dataset_is_refused(inputs, reference):
    nested = reference / "train" / "nested"
    with pytest.raises(GenerateError, match="inside the dataset"):
        _generate(inputs, nested)
    assert not nested.exists()


def test_rerunning_the_same_dataset_resumes_in_its_folder(inputs, reference):
    summary = _generate(inputs, reference, n=N)
    assert summary["resumed_from"] == N and summary["rendered"] == 0


def _cli(capsys, *argv: str) -> tuple[int, list[str]]:
    from clients.cli import main

    rc = main(["generate", *argv, "--no-progress"])
    return rc, capsys.readouterr().err.strip().splitlines()


def test_keyloc_generate_on_an_existing_file_is_one_line(inputs, tmp_path, capsys):
    out = tmp_path / "a_file"
    out.write_text("x")
    rc, err = _cli(capsys, "--mesh", str(inputs["mesh"]), "--keypoints", str(inputs["kp"]), "-n", "1",
                   "--out", str(out), "--units", "m", "--config", str(inputs["config_path"]))  # fmt: skip
    assert rc == 2 and len(err) == 1 and str(out) in err[0] and "is a file" in err[0]
    assert out.read_text() == "x"


@pytest.fixture(scope="module")
def millimetre_object(tmp_path_factory):
    """The test object written in millimetres, and a keypoint file made for it read as metres (204 m)."""
    from _control_common import two_box_mesh, write_keypoints

    tmp = tmp_path_factory.mktemp("mmobj")
    mesh = two_box_mesh()
    mesh.apply_scale(1000.0)
    path = tmp / "two_boxes_mm.ply"
    mesh.export(path)
    lm = load_mesh(path, "m")
    kp = write_keypoints(tmp / "kp.json", lm, np.asarray(lm.mesh.vertices[:4]))
    return path, kp, lm.diameter


def test_keyloc_generate_refuses_a_millimetre_mesh_read_as_metres(
    inputs, millimetre_object, tmp_path, capsys
):
    mesh, kp, diameter = millimetre_object
    out = tmp_path / "ds"
    rc, err = _cli(capsys, "--mesh", str(mesh), "--keypoints", str(kp), "-n", "1", "--out", str(out),
                   "--units", "m", "--config", str(inputs["config_path"]))  # fmt: skip
    assert rc == 2 and len(err) == 1 and not out.exists()
    assert f"{diameter:.4g} m" in err[0] and "1 mm - 20 m" in err[0] and "--force" in err[0]


def test_keyloc_generate_force_renders_the_implausible_size(inputs, millimetre_object, tmp_path, capsys):
    mesh, kp, _ = millimetre_object
    out = tmp_path / "ds"
    rc, _ = _cli(capsys, "--mesh", str(mesh), "--keypoints", str(kp), "-n", "1", "--out", str(out),
                 "--units", "m", "--config", str(inputs["config_path"]), "--force")  # fmt: skip
    assert rc == 0 and len(Dataset(out)) == 1
