"""The two-stage estimator (nn_server/two_stage/model.py): the crop rule maps back exactly, a checkpoint rebuilds both
stages, a frame without the object gets the documented "not found" reply over the socket, and a tiny model
trained for a minute on pool views beats learning-free predictors on held-out renders."""

from __future__ import annotations

import numpy as np
import pytest

from keyloc.assets import default_object_path

TINY = {
    "crop_size": 64,
    "localizer_hw": [60, 80],
    "keypoint_model": {"name": "cropnet", "stem": 16, "widths": [16, 32, 48], "decoder": 24},
    "localizer_model": {"name": "centernet", "stem": 8, "widths": [12, 24, 32], "decoder": 16},
}


@pytest.fixture(scope="module")
def obj(tmp_path_factory):
    import json

    from clients.stream import object_geometry
    from keyloc.mesh import load_mesh
    from tests._control_common import write_keypoints

    tmp = tmp_path_factory.mktemp("two_stage")
    lm = load_mesh(default_object_path(), "m")
    kp_path = write_keypoints(tmp / "kp.json", lm, lm.mesh.vertices[::16])
    return tmp, lm, kp_path, json.loads(kp_path.read_text()), object_geometry(lm)


def _model(obj, cfg=None):
    from nn_server.two_stage.model import ObjectGeometry, TwoStage, TwoStageConfig

    _, lm, _, kp_json, geo = obj
    names = [k["name"] for k in kp_json["keypoints"]]
    xyz = np.array([k["xyz"] for k in kp_json["keypoints"]])
    return TwoStage(
        TwoStageConfig.from_dict(cfg or TINY), names, kp_json["sha256"], xyz, ObjectGeometry(**geo)
    )


def test_the_crop_rule_maps_image_to_crop_and_back_exactly():
    from nn_server import augment as G
    from nn_server.two_stage.composite import crop_affine_for_box, crop_side

    rng = np.random.default_rng(0)
    for _ in range(200):
        x0, y0 = rng.uniform(-50, 600, size=2)
        box = np.array([x0, y0, x0 + rng.uniform(5, 300), y0 + rng.uniform(5, 300)])
        A = crop_affine_for_box(box, (128, 128), 1.25, rng, (0.85, 1.15), 0.1)
        uv = rng.uniform(-100, 700, size=(50, 2))
        back = G.apply_affine(G.invert(A), G.apply_affine(A, uv))
        assert np.abs(back - uv).max() < 1e-9
    # without jitter: the box centre goes to the crop centre, the crop side covers 1.25 x the larger box side
    box = np.array([100.0, 50.0, 199.0, 109.0])  # pixel extents 100 x 60
    A = crop_affine_for_box(box, (128, 128), 1.25)
    assert np.allclose(G.apply_affine(A, [[149.5, 79.5]]), [[63.5, 63.5]], atol=1e-12)
    assert crop_side(box, 1.25) == 125.0 and np.isclose(A[0, 0], 128 / 125.0)
    # the crop's pixel edges: image x = 149.5 -+ 62.5 lands on -0.5 and 127.5
    assert np.allclose(G.apply_affine(A, [[87.0, 79.5], [212.0, 79.5]])[:, 0], [-0.5, 127.5], atol=1e-12)


def test_a_checkpoint_rebuilds_both_stages_bit_for_bit(obj):
    import torch

    from nn_server.two_stage.model import TwoStage

    tmp = obj[0]
    m = _model(obj)
    m.kp.calibration = {"scales": {"softmax": 0.5}}
    m.elapsed_s = {"keypoints": 12.5, "localizer": 11.0}
    path = m.save(tmp / "ts.pt")
    m2 = TwoStage.from_checkpoint(path)
    for a, b in ((m.kp.model, m2.kp.model), (m.loc.model, m2.loc.model)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert m2.config == m.config and m2.keypoint_names == m.keypoint_names
    assert m2.keypoints_sha256 == m.keypoints_sha256 and np.array_equal(m2.keypoints_xyz, m.keypoints_xyz)
    assert m2.kp.calibration == {"scales": {"softmax": 0.5}} and m2.elapsed_s == m.elapsed_s
    img = np.random.default_rng(1).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    box = np.array([40.0, 30.0, 90.0, 80.0])
    r1, r2 = m.predict(img, box, t=4, seed=3), m2.predict(img, box, t=4, seed=3)
    assert np.array_equal(r1["uv"], r2["uv"]) and np.array_equal(r1["cov"], r2["cov"])


def test_an_image_without_the_object_gets_the_not_found_reply_over_the_socket(obj, service_factory):
    from protocol.client import Client

    tmp = obj[0]
    m = _model(obj)
    path = m.save(tmp / "untrained.pt")
    nn = service_factory("nn_server")
    with Client(nn.endpoint) as c:
        c.call("load", {"path": str(path)})
        grey = np.full((120, 160, 3), 128, np.uint8)
        res, _ = c.call("predict", {"t": 1}, {"image": grey})
        # an untrained localiser starts at CenterNet's prior sigmoid(-2.19) = 0.10, under min_score 0.2
        assert res["found"] is False and res["keypoints"] == [] and res["box"] is None
        assert "below 0.2" in res["reason"] and res["localizer_score"] < 0.2
        res, _ = c.call("predict", {"t": 2, "box": [40, 30, 90, 80]}, {"image": grey})
        assert (
            res["found"] is True
            and res["box_source"] == "caller"
            and len(res["keypoints"]) == len(obj[3]["keypoints"])
        )


@pytest.fixture(scope="module")
def trained(obj, tmp_path_factory):
    """A tiny model trained for a fixed number of steps (not seconds: the machine may be shared) on a 320-view
    pool at 160x120, and 20 held-out frames with occluders."""
    from keyloc.control.groundtruth import render_frame
    from keyloc.control.pool import ViewRenderer
    from keyloc.control.randomize import RandomizationConfig, for_mesh, sample_frame
    from keyloc.render.renderer import Renderer
    from nn_server.two_stage import composite as CP
    from nn_server.two_stage.model import StageLoop

    _, lm, _, kp_json, _ = obj
    xyz = np.array([k["xyz"] for k in kp_json["keypoints"]])
    cfg = for_mesh(RandomizationConfig(width=160, height=120, fx=160.0, fy=160.0, cx=79.5, cy=59.5,
                                       distance_range_m=(0.25, 0.35), rotation_mode="upright"), lm.mesh)  # fmt: skip
    vr = ViewRenderer(lm.mesh, xyz, cfg, 0)
    views = [vr.view(i) for i in range(320)]
    vr.close()
    import dataclasses

    held_cfg = dataclasses.replace(cfg, occluder_probability=0.6)
    with Renderer(160, 120) as r:
        held = [render_frame(r, sample_frame(held_cfg, 1000, i), lm.mesh, xyz) for i in range(20)]
    m = _model(obj, {**TINY, "localizer_hw": [48, 64], "crop_size": 48})
    bd = [CP.Backdrops(None, seed=s, bank_size=32) for s in (0, 1)]

    def kp_batch(rng):
        return m.keypoint_batch([views[i] for i in rng.integers(0, len(views), 16)], rng, bd[0])

    def loc_batch(rng):
        return m.localizer_batch([views[i] for i in rng.integers(0, len(views), 16)], rng, bd[1])

    loops = [
        StageLoop("keypoints", m.kp, kp_batch, 1e9, max_steps=600),
        StageLoop("localizer", m.loc, loc_batch, 1e9, max_steps=500),
    ]
    for lp in loops:
        lp.start()
    for lp in loops:
        lp.join()
    return m, views, held, loops


def test_a_tiny_two_stage_model_beats_learning_free_predictors_on_held_out_renders(trained):
    m, views, held, loops = trained
    assert all(lp.status()["error"] is None for lp in loops)
    mean_uv = np.mean([v.uv for v in views], axis=0)  # the constant predictor: the training views' mean
    e_model, e_const, e_shuf, found, inside = [], [], [], 0, 0
    for i, f in enumerate(held):
        inst = f.instances[0]
        r = m.predict(f.rgb, t=1)
        inf = inst.vis != 0
        b = inst.bbox_obj
        if r["found"]:
            found += 1
            cu, cv = (r["box"][0] + r["box"][2]) / 2, (r["box"][1] + r["box"][3]) / 2
            inside += int(b[0] <= cu <= b[0] + b[2] and b[1] <= cv <= b[1] + b[3])
            e_model.append(np.linalg.norm(r["uv"] - inst.uv, axis=1)[inf])
        else:
            e_model.append(np.full(int(inf.sum()), np.inf))
        e_const.append(np.linalg.norm(mean_uv - inst.uv, axis=1)[inf])
        other = held[(i + 1) % len(held)].instances[0].uv  # a frame's keypoints given another frame's truth
        e_shuf.append(np.linalg.norm(other - inst.uv, axis=1)[inf])
    e_model, e_const, e_shuf = map(np.concatenate, (e_model, e_const, e_shuf))
    pck = {
        k: float((e <= 5.0).mean())
        for k, e in (("model", e_model), ("constant", e_const), ("shuffled", e_shuf))
    }
    print(f"PCK@5 (160x120 images): {pck}; localiser found {found}/20, centre inside {inside}")
    assert found >= 16 and inside >= 14  # the localiser finds the object
    assert pck["model"] >= 0.25  # a learning-free predictor reaches about 0.03 here
    assert pck["model"] >= 4 * max(pck["constant"], pck["shuffled"], 0.02)


def test_keyloc_train_from_a_pool_writes_a_two_stage_checkpoint_and_resumes(obj, tmp_path):
    import json
    import subprocess
    import sys

    from keyloc.control.pool import PoolSpec, ViewRenderer, pool_manifest
    from keyloc.control.randomize import RandomizationConfig, for_mesh
    from keyloc.formats.pool import write_manifest
    from nn_server.checkpoint import load_checkpoint
    from nn_server.two_stage.model import is_two_stage
    from tests.conftest import REPO

    _, lm, _, kp_json, _ = obj
    xyz = np.array([k["xyz"] for k in kp_json["keypoints"]])
    cfg = for_mesh(RandomizationConfig(width=160, height=120, fx=160.0, fy=160.0, cx=79.5, cy=59.5,
                                       distance_range_m=(0.25, 0.35)), lm.mesh)  # fmt: skip
    pool = tmp_path / "pool"
    spec = PoolSpec(lm.sha256, "m", kp_json["sha256"], cfg.to_json(), 0)
    write_manifest(pool, pool_manifest(spec, 64, lm, kp_json, "test"), kp_json)
    vr = ViewRenderer(lm.mesh, xyz, cfg, 0)
    vr.shard(pool, 0, 64)
    vr.close()
    (tmp_path / "ts.json").write_text(json.dumps({**TINY, "localizer_hw": [48, 64], "crop_size": 48}))
    cmd = [sys.executable, "-m", "clients.cli", "train", "--pool", str(pool), "--out", str(tmp_path / "m.pt"),
           "--minutes", "0.1", "--two-stage", str(tmp_path / "ts.json")]  # fmt: skip
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    ck = load_checkpoint(tmp_path / "m.pt")
    assert is_two_stage(ck) and ck["step"] > 0 and ck["localizer"]["step"] > 0
    used = ck["two_stage"]["elapsed_s"]
    assert 0.8 * 6 <= used["keypoints"] <= 6 + 5  # the budget is training time, stopped within a step
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--resume" in r.stderr and "--overwrite" in r.stderr
    r = subprocess.run(cmd + ["--resume"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    ck2 = load_checkpoint(tmp_path / "m.pt")
    assert ck2["step"] > ck["step"] and ck2["two_stage"]["elapsed_s"]["keypoints"] > used["keypoints"] + 3


def _two_copies(obj, held):
    """A 160x120 render with two copies of the object side by side (the orientations of two held-out frames),
    and each copy's ground-truth keypoints and box."""
    from keyloc.camera import project
    from keyloc.render.renderer import Renderer, SceneObject

    _, lm, _, kp_json, _ = obj
    xyz = np.array([k["xyz"] for k in kp_json["keypoints"]])
    K = np.array([[160.0, 0, 79.5], [0, 160.0, 59.5], [0, 0, 1]])
    poses = [(held[0].instances[0].R, np.array([-0.075, 0.0, 0.36])),
             (held[1].instances[0].R, np.array([0.075, 0.0, 0.36]))]  # fmt: skip
    with Renderer(160, 120) as r:
        img = r.render([SceneObject(lm.mesh, R, t) for R, t in poses], K, bg_color=(90, 90, 90)).rgb
    gt = []
    for R, t in poses:
        v = project(lm.mesh.vertices, K, R, t)[0]
        gt.append({"uv": project(xyz, K, R, t)[0], "box": [*v.min(0), *v.max(0)]})
    return img, gt


def test_two_instances_in_one_frame_are_both_found_and_each_crop_keeps_to_its_own(obj, trained):
    m = trained[0]
    img, gt = _two_copies(obj, trained[2])
    found, _ = m.detect(img, 4)
    print("instances", [(round(d["score"], 2), [round(v) for v in d["box"]]) for d in found])
    assert len(found) == 2
    for j, g in enumerate(gt):  # each copy has exactly one detection whose centre lies in its box
        b = g["box"]
        inside = [d for d in found if b[0] <= d["centre"][0] <= b[2] and b[1] <= d["centre"][1] <= b[3]]
        assert len(inside) == 1
        r = m.predict(img, np.asarray(inside[0]["box"]), t=1)
        own = np.median(np.linalg.norm(r["uv"] - g["uv"], axis=1))
        other = np.median(np.linalg.norm(r["uv"] - gt[1 - j]["uv"], axis=1))
        assert own < other / 3, (own, other)


def test_an_image_without_the_object_has_no_instance(trained):
    grey = np.full((120, 160, 3), 90, np.uint8)
    found, best = trained[0].detect(grey, 4)
    assert found == [] and best < trained[0].min_score


def test_predict_with_max_instances_gives_one_posed_result_per_instance_through_the_services(
    obj, trained, scene_service, nn_service, tmp_path
):
    import json
    import subprocess
    import sys

    import cv2

    from clients.predictor import PredictConfig, Predictor, load_keypoint_set
    from keyloc.camera import Camera
    from tests.conftest import REPO

    m, _, held, _ = trained
    img, gt = _two_copies(obj, held)
    model = m.save(tmp_path / "m.pt")
    cam = Camera(np.array([[160.0, 0, 79.5], [0, 160.0, 59.5], [0, 0, 1]]), 160, 120)
    ks = load_keypoint_set(obj[2])
    with Predictor(scene_service, nn_service, model, ks, PredictConfig(mc=2)) as pr:
        res = pr.predict_instances(img, cam, 4)
        none = pr.predict_instances(np.full_like(img, 90), cam, 4)
        single = pr.predict(img, cam)
    assert res["n_instances"] == 2 and none["n_instances"] == 0 and none["instances"] == []
    first, second = res["instances"]
    assert first["box_source"] == second["box_source"] == "localizer" and first["box"] != second["box"]
    assert first["localizer_score"] >= second["localizer_score"] >= m.min_score
    # the single-instance result is the first instance's (the same crop, keypoints and pose)
    assert [k["uv"] for k in single["keypoints"]] == [k["uv"] for k in first["keypoints"]]
    for r in res["instances"]:
        assert len(r["keypoints"]) == len(ks.names) and "pose" in r and "confidence" in r
    # each instance's pose (when PnP found one) lies nearer its own copy than the other
    centres = [np.array([-0.075, 0.0, 0.36]), np.array([0.075, 0.0, 0.36])]
    for r in res["instances"]:
        if r["pose"].get("success"):
            d = [np.linalg.norm(np.asarray(r["pose"]["t"]) - c) for c in centres]
            u = (r["box"][0] + r["box"][2]) / 2  # the copy whose box centre is nearest this detection's
            own = int(np.argmin([abs(u - (g["box"][0] + g["box"][2]) / 2) for g in gt]))
            assert d[own] < d[1 - own], (d, own)
    # the CLI writes the list, and one overlay with both
    cv2.imwrite(str(tmp_path / "two.png"), img[:, :, ::-1])
    (tmp_path / "cam.json").write_text(json.dumps({"K": cam.K.tolist(), "width": 160, "height": 120}))
    cmd = [sys.executable, "-m", "clients.cli", "predict", "--model", str(model), "--image", str(tmp_path / "two.png"),
           "--camera", str(tmp_path / "cam.json"), "--keypoints", str(obj[2]), "--out", str(tmp_path / "r.json"),
           "--overlay", str(tmp_path / "o.png"), "--max-instances", "4", "--mc", "2",
           "--scene", scene_service, "--nn", nn_service]  # fmt: skip
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode in (0, 2), p.stderr[-2000:]
    out = json.loads((tmp_path / "r.json").read_text())
    assert out["n_instances"] == 2 and [r["instance"] for r in out["instances"]] == [0, 1]
    assert (tmp_path / "o.png").stat().st_size > 0
