"""A two-stage model of a real scanned mesh (the LM-O duck: 2,365 convex-hull vertices) loads and predicts through
both services: the object's hull travels as a binary buffer, never in the JSON header (64 KiB), which the duck's
hull alone exceeds 2.5 times."""

from __future__ import annotations

import json

import numpy as np
import pytest

from protocol.envelope import MAX_HEADER_BYTES

TINY = {
    "crop_size": 64,
    "localizer_hw": [60, 80],
    "keypoint_model": {"name": "cropnet", "stem": 16, "widths": [16, 32, 48], "decoder": 24},
    "localizer_model": {"name": "centernet", "stem": 8, "widths": [12, 24, 32], "decoder": 16},
}


@pytest.fixture(scope="module")
def duck(shared_data, tmp_path_factory):
    from clients.stream import object_geometry
    from keyloc.mesh import load_mesh
    from tests._control_common import write_keypoints

    root = shared_data / "lmo_bop_subset"
    lm = load_mesh(root / "models" / "obj_000009.ply", "mm")
    tmp = tmp_path_factory.mktemp("duck")
    kp_path = write_keypoints(tmp / "kp.json", lm, lm.mesh.vertices[:: len(lm.mesh.vertices) // 10][:10])
    return root, lm, kp_path, object_geometry(lm), tmp


def _untrained(duck):
    from keyloc.keypoints import load_model_keypoints
    from nn_server.two_stage.model import ObjectGeometry, TwoStage, TwoStageConfig

    _, _, kp_path, geo, tmp = duck
    ks = load_model_keypoints(kp_path)
    model = TwoStage(TwoStageConfig.from_dict(TINY), ks.names, ks.sha256, ks.xyz, ObjectGeometry(**geo))
    return model, model.save(tmp / "duck.pt"), ks


def test_the_ducks_hull_alone_is_larger_than_a_header(duck):
    assert len(duck[3]["hull_m"]) == 2365
    assert len(json.dumps(duck[3]["hull_m"])) > 2 * MAX_HEADER_BYTES


def test_a_model_of_the_scanned_duck_loads_and_predicts_a_real_photo_through_both_services(
    duck, scene_service, nn_service
):
    from clients.predictor import PredictConfig, Predictor
    from keyloc.camera import load_camera
    from keyloc.formats.bop_reader import Dataset

    root = duck[0]
    model, path, ks = _untrained(duck)
    ds = Dataset(root, "test")
    scene, im = next(iter(ds.frames()))
    frame = ds.frame(scene, im)
    image = ds.load_rgb(frame)
    camera = load_camera(root / "camera.json")
    with Predictor(scene_service, nn_service, path, ks, PredictConfig(mc=2)) as pr:
        # the hull arrives whole and exact: the refine pass and the box rule use every vertex
        assert pr.hull.shape == (2365, 3) and np.array_equal(pr.hull, np.asarray(model.geometry.hull_m))
        res = pr.predict(image, camera)
        assert res["found"] in (True, False) and set(res["pose"]) >= {"R", "t", "success"}
        # a caller's box: the keypoint stage runs on the real photo whatever the untrained localiser says
        est = pr.keypoint_prediction(image)(np.array([250.0, 150.0, 330.0, 230.0]))
        assert est["found"] is True and est["uv"].shape == (10, 2) and np.isfinite(est["cov"]).all()


def test_the_stream_trainers_load_by_config_carries_the_scanned_hull(duck, service_factory):
    from clients.stream import two_stage_config
    from protocol.typed import NNClient

    _, lm, kp_path, geo, _ = duck
    nn = service_factory("nn_server")
    with NNClient(nn.endpoint) as c:
        res, bufs = c.load(config=two_stage_config(json.loads(kp_path.read_text()), lm, TINY))
    assert res["model"]["geometry"]["hull_vertices"] == 2365
    assert np.array_equal(bufs["hull_m"], np.asarray(geo["hull_m"]))
