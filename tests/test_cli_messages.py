"""What a new user reads: one line naming the file, the field and the flag on a refused input, checked before any
service starts, and the summary lines of `keyloc predict`, `keyloc pool` and `keyloc generate` (no services: the
predictor, the pool renderer and the dataset generator are stand-ins here)."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from keyloc.camera import CameraFileError, load_camera, project

K = [[140.0, 0.0, 63.5], [0.0, 140.0, 47.5], [0.0, 0.0, 1.0]]
CAM = {"K": K, "width": 128, "height": 96}
XYZ = np.array(
    [[x, y, z] for x in (-0.03, 0.03) for y in (-0.02, 0.02) for z in (-0.015, 0.015)], np.float64
)  # a box's corners, metres
POSE_T = np.array([0.0, 0.0, 0.5])
OTHER_SHA = "f" * 64


def _keyloc(capsys, *argv: str) -> tuple[int, list[str], list[str]]:
    """keyloc ARGV in this process: (exit code, stdout lines, stderr lines)."""
    from clients.cli import main

    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out.strip().splitlines(), cap.err.strip().splitlines()


@pytest.fixture
def files(tmp_path):
    """A keypoint file, a camera, two 128x96 images in a folder, one 64x48 image and a (dummy) model file."""
    from keyloc.keypoints import Keypoint, KeypointSet, MeshRef, load_keypoints, save_keypoints

    kps = [Keypoint(f"kp{i:02d}", [float(c) for c in p], None, "manual") for i, p in enumerate(XYZ)]
    kp = save_keypoints(KeypointSet(MeshRef("absent.ply", "0" * 64, 1.0), kps), tmp_path / "kp.json")
    (tmp_path / "cam.json").write_text(json.dumps(CAM))
    (tmp_path / "images").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "images" / f"{i:06d}.png"), np.full((96, 128, 3), 40 * i, np.uint8))
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((48, 64, 3), np.uint8))
    (tmp_path / "model.pt").write_bytes(b"not read here")
    return {
        "dir": tmp_path,
        "kp": kp,
        "sha": load_keypoints(kp).sha256,
        "cam": tmp_path / "cam.json",
        "images": tmp_path / "images",
        "image": tmp_path / "images" / "000000.png",
        "small": tmp_path / "small.png",
        "model": tmp_path / "model.pt",
    }


def _predict_argv(f, *extra: str, image=None, model=None) -> list[str]:
    return [
        "predict", "--model", str(model or f["model"]), "--image", str(image or f["image"]), "--camera",
        str(f["cam"]), "--keypoints", str(f["kp"]), "--out", str(f["dir"] / "out"), *extra,
    ]  # fmt: skip


# ---------------------------------------------------------------------------------------------- 1. camera files


def test_a_camera_json_without_height_names_the_file_and_the_field(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps({"K": K, "width": 128}))
    with pytest.raises(CameraFileError) as e:
        load_camera(p)
    assert str(p) in str(e.value) and "'height'" in str(e.value)


def test_a_camera_json_without_K_names_the_file_and_the_field(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps({"width": 128, "height": 96, "dist": [0, 0, 0, 0, 0]}))
    with pytest.raises(CameraFileError) as e:
        load_camera(p)
    msg = str(e.value)
    assert str(p) in msg and "'K'" in msg and "not a keyloc" not in msg


def test_every_camera_refusal_names_the_file(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps({**CAM, "width": 0}))
    with pytest.raises(CameraFileError, match="positive") as e:
        load_camera(p)
    assert str(e.value).startswith(f"{p}: ")
    p.write_text(json.dumps({"fx": 140.0, "fy": 140.0, "cy": 47.5, "width": 128, "height": 96}))
    with pytest.raises(CameraFileError, match="BOP camera JSON lacks field 'cx'") as e:
        load_camera(p)
    assert str(e.value).startswith(f"{p}: ")


def test_keyloc_predict_with_a_camera_without_K_is_one_line_naming_it(files, capsys, monkeypatch):
    monkeypatch.setattr("clients.cmd_predict._predictor", _no_services)
    files["cam"].write_text(json.dumps({"width": 128, "height": 96}))
    rc, _, err = _keyloc(capsys, *_predict_argv(files))
    assert rc != 0 and len(err) == 1 and str(files["cam"]) in err[0] and "'K'" in err[0]


# ---------------------------------------------------------------------------------------------- predict stand-ins


@contextlib.contextmanager
def _no_services(args, keypoints, config):
    raise AssertionError("the services were started before the input was checked")
    yield  # pragma: no cover


class FakePredictor:
    """Stands in for clients.predictor.Predictor: a loaded model trained on keypoint set `sha`; the image
    stems in `no_pose` get no pose, those in `invalid` an invalid one; with `refuse` predict raises the NN
    service's keypoint-set refusal."""

    def __init__(self, sha: str, no_pose=(), invalid=(), refuse: bool = False) -> None:
        self.model_info = {"loaded": True, "model": {"keypoints_sha256": sha}}
        self.sha, self.no_pose, self.invalid, self.refuse = sha, set(no_pose), set(invalid), refuse
        self.calls = 0

    def predict(self, image, camera, prior_uv=None, prior_valid=None, decode_ms=0.0) -> dict:
        from protocol.errors import RemoteError

        self.calls += 1
        if self.refuse:
            raise RemoteError(
                "predict",
                {
                    "code": "bad_request",
                    "message": f"the model was trained for keypoint set {self.sha}",
                    "field": "keypoints_sha256",
                },
            )
        stem = f"{self.calls - 1:06d}"
        ok = stem not in self.no_pose
        pose = {"success": ok, "R": np.eye(3).tolist() if ok else None, "t": POSE_T.tolist() if ok else None}
        return {"keypoints": [], "pose": pose, "confidence": {"valid": ok and stem not in self.invalid}}


def _fake(monkeypatch, predictor: FakePredictor) -> None:
    @contextlib.contextmanager
    def factory(args, keypoints, config):
        yield predictor

    monkeypatch.setattr("clients.cmd_predict._predictor", factory)


# ---------------------------------------------------------------------------------------------- 2. keypoint hash


def test_the_keypoint_hash_refusal_names_the_file_and_both_hashes(files, capsys, monkeypatch):
    """The NN service's refusal (the model loaded without reporting its hash) becomes one line naming both."""
    fake = FakePredictor(OTHER_SHA, refuse=True)
    fake.model_info = {"loaded": True, "model": {}}
    _fake(monkeypatch, fake)
    rc, _, err = _keyloc(capsys, *_predict_argv(files))
    assert rc == 1 and len(err) == 1
    assert str(files["kp"]) in err[0] and files["sha"] in err[0] and OTHER_SHA in err[0]


def test_a_model_for_another_keypoint_set_is_refused_before_any_image(files, capsys, monkeypatch):
    fake = FakePredictor(OTHER_SHA)
    _fake(monkeypatch, fake)
    rc, _, err = _keyloc(capsys, *_predict_argv(files, image=files["images"]))
    assert rc == 1 and fake.calls == 0 and len(err) == 1
    assert str(files["kp"]) in err[0] and files["sha"] in err[0] and OTHER_SHA in err[0]
    assert not (files["dir"] / "out").exists()


# ---------------------------------------------------------------------------------------------- 3. before services


def test_a_missing_model_is_refused_before_the_services_start(files, capsys, monkeypatch):
    monkeypatch.setattr("clients.cmd_predict._predictor", _no_services)
    missing = files["dir"] / "nope.pt"
    rc, _, err = _keyloc(capsys, *_predict_argv(files, model=missing))
    assert rc != 0 and len(err) == 1 and str(missing) in err[0] and "--model" in err[0]


def test_an_image_of_another_size_than_the_camera_is_refused_before_the_services_start(
    files, capsys, monkeypatch
):
    monkeypatch.setattr("clients.cmd_predict._predictor", _no_services)
    rc, _, err = _keyloc(capsys, *_predict_argv(files, image=files["small"]))
    assert rc != 0 and len(err) == 1
    assert str(files["small"]) in err[0] and "64x48" in err[0] and "128x96" in err[0] and "--camera" in err[0]


@pytest.mark.parametrize("mc", ["0", "-3", "1000"])
def test_a_bad_mc_is_refused_before_the_services_start(files, capsys, monkeypatch, mc):
    monkeypatch.setattr("clients.cmd_predict._predictor", _no_services)
    rc, _, err = _keyloc(capsys, *_predict_argv(files, "--mc", mc))
    assert rc != 0 and len(err) == 1 and f"--mc {mc}" in err[0] and "[1, 256]" in err[0]


# ---------------------------------------------------------------------------------------------- 6. batch summary


def test_predict_over_a_folder_ends_with_how_many_images_got_a_pose(files, capsys, monkeypatch):
    _fake(monkeypatch, FakePredictor(files["sha"], no_pose={"000001"}, invalid={"000002"}))
    rc, out, _ = _keyloc(capsys, *_predict_argv(files, image=files["images"]))
    assert rc == 2  # one image without a pose
    assert out[-1] == "predict: 2 of 3 images with a pose, 1 valid"
    assert len([o for o in out if o.startswith("wrote ")]) == 3


def test_predict_of_one_image_prints_no_batch_summary(files, capsys, monkeypatch):
    _fake(monkeypatch, FakePredictor(files["sha"]))
    rc, out, _ = _keyloc(capsys, *_predict_argv(files))
    assert rc == 0 and out == [f"wrote {files['dir'] / 'out'}"]


# ---------------------------------------------------------------------------------------------- 7. mc in the result


def _offline_predictor(kp_path: Path, mc: int | None):
    """A clients.predictor.Predictor without services: its NN client answers as the NN service does at its
    default t = 20 (the exact keypoints, the covariance block naming t), PnP runs in this process."""
    from clients.predictor import PnPSpec, PredictConfig, Predictor, confidence_params, load_keypoint_set
    from keyloc.convert.estimate import solve_in_process

    class NN:
        def predict(self, image, **args):
            t = args.get("t", 20)
            uv, _ = project(XYZ, np.array(K), np.eye(3), POSE_T)
            kps = [{"uv": list(u), "cov": [[1.0, 0.0], [0.0, 1.0]], "score": 0.9} for u in uv]
            return {"keypoints": kps, "covariance": {"method": "moments", "t": t}, "model": {}}, {}

    p = Predictor.__new__(Predictor)
    p.nn, p.keypoints = NN(), load_keypoint_set(kp_path)
    p.config = PredictConfig(pnp=PnPSpec(), mc=mc, min_score=0.1, refine=False)
    p.model_path, p.nn_args, p.two_stage, p.hull = "model.pt", {}, False, None
    p.confidence_params = confidence_params(None, None)
    p.solve = lambda uv, cov, K_, used, spec=None: solve_in_process(p.keypoints.xyz, K_)(
        uv, cov, used, spec or p.config.pnp
    )
    return p


@pytest.mark.parametrize(("mc", "used"), [(None, 20), (5, 5)])
def test_the_result_names_the_mc_passes_used(files, mc, used):
    from keyloc.camera import Camera

    p = _offline_predictor(files["kp"], mc)
    res = p.predict(np.zeros((96, 128, 3), np.uint8), Camera(K=K, width=128, height=96))
    assert res["pose"]["success"] and res["mc"] == used


# ---------------------------------------------------------------------------------------------- 4. evaluate a pool


def test_keyloc_evaluate_on_a_view_pool_says_it_is_a_pool(files, capsys):
    pool = files["dir"] / "pool"
    (pool / "shards").mkdir(parents=True)
    (pool / "manifest.json").write_text(json.dumps({"format": "keyloc.pool", "version": 1, "n_views": 64}))
    rc, _, err = _keyloc(
        capsys, "evaluate", "--model", str(files["model"]), "--dataset", str(pool), "--keypoints",
        str(files["kp"]), "--out", str(files["dir"] / "report"), "--no-progress",
    )  # fmt: skip
    assert rc != 0 and len(err) == 1
    assert f"{pool} is a view pool (keyloc pool), not a dataset: make one with keyloc generate" in err[0]


# ---------------------------------------------------------------------------------------------- 5. pool, generate


def test_keyloc_pool_prints_only_its_human_line(files, capsys, monkeypatch):
    summary = {
        "out": "/p",
        "n_views": 64,
        "rendered": 64,
        "resumed_from": 0,
        "seconds": 2.0,
        "views_per_s": 32.0,
    }
    monkeypatch.setattr("clients.cmd_pool.render_pool", lambda *a, **kw: summary)
    rc, out, _ = _keyloc(
        capsys, "pool", "--mesh", "m.ply", "--keypoints", str(files["kp"]), "-n", "64", "--out", "/p",
        "--no-progress",
    )  # fmt: skip
    assert rc == 0 and out == ["wrote a pool of 64 views to /p (64 rendered now at 32.0 views/s)"]


def test_keyloc_generate_prints_only_its_human_line(files, capsys, monkeypatch):
    summary = {"out": "/d", "n_frames": 10, "rendered": 10, "resumed_from": 0, "frames_per_s": 2.5}
    monkeypatch.setattr("keyloc.control.generate.generate", lambda *a, **kw: summary)
    monkeypatch.setattr("keyloc.control.generate.set_thread_env", lambda: None)
    rc, out, _ = _keyloc(
        capsys, "generate", "--mesh", "m.ply", "--keypoints", str(files["kp"]), "-n", "10", "--out", "/d",
        "--no-progress",
    )  # fmt: skip
    assert rc == 0 and out == ["wrote 10 frames to /d (10 rendered now at 2.50 frames/s)"]
