"""pipeline.py pieces that need no service: PnP spec strings, priors, keypoint-set files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clients.predictor import (
    COV_FLOOR_PX2,
    KeypointSet,
    PnPSpec,
    floor_covariances,
    load_keypoint_set,
    load_prior,
)
from keyloc.keypoints import Keypoint, MeshRef, save_keypoints
from keyloc.keypoints import KeypointSet as FileSet

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(
    "text,method,ransac,refine",
    [
        ("epnp_iterative", "epnp_iterative", False, None),
        ("ransac+sqpnp", "sqpnp", True, None),
        ("iterative+weighted", "iterative", False, "weighted"),
        ("RANSAC+p3p+lm", "p3p", True, "lm"),
    ],
)
def test_pnp_spec_round_trips_the_result_method_string(text, method, ransac, refine):
    spec = PnPSpec.parse(text)
    assert (spec.method, spec.ransac, spec.refine) == (method, ransac, refine)
    assert str(spec) == text.lower()
    assert PnPSpec.parse(str(spec)) == spec


@pytest.mark.parametrize("text", ["", "dlt", "ransac", "epnp+gn", "epnp+lm+weighted", "lm+epnp"])
def test_pnp_spec_rejects_what_is_not_a_method(text):
    with pytest.raises(ValueError):
        PnPSpec.parse(text)


def _kpset(n=4):
    xyz = np.array([[0.01, 0.02, 0.03], [-0.02, 0.01, 0.0], [0.0, -0.03, 0.01], [0.03, 0.0, -0.02]])[:n]
    return KeypointSet([f"kp{i:02d}" for i in range(n)], xyz, None, None, 1.0)


def test_pose_prior_is_projected_with_the_camera(tmp_path):
    ks = _kpset()
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    p = tmp_path / "prior.json"
    p.write_text(json.dumps({"type": "pose", "R": R.tolist(), "t": t.tolist(), "frame": "T_cam_model"}))
    uv, valid = load_prior(p, ks, K)
    x = ks.xyz + t
    np.testing.assert_allclose(uv, 600.0 * x[:, :2] / x[:, 2:] + [320.0, 240.0])
    assert valid.all()


def test_uv_prior_keeps_nan_rows_invalid_and_joint_priors_are_refused(tmp_path):
    ks = _kpset()
    p = tmp_path / "prior.json"
    p.write_text(
        json.dumps({"type": "uv", "uv": [[1, 2], [3, 4], [None, None], [5, 6]]}).replace("null", "NaN")
    )
    uv, valid = load_prior(p, ks, K)
    assert valid.tolist() == [True, True, False, True] and uv[2].tolist() == [0.0, 0.0]
    p.write_text(json.dumps({"type": "joints", "names": ["a"], "positions": [0.0]}))
    with pytest.raises(ValueError, match="articulated"):
        load_prior(p, ks, K)
    p.write_text(json.dumps({"type": "uv", "uv": [[1, 2]]}))
    with pytest.raises(ValueError, match="1 prior points for 4"):
        load_prior(p, ks, K)


def test_keypoint_set_file_is_read_with_its_hash_and_mesh_path(tmp_path):
    (tmp_path / "m.ply").write_text("ply")
    fs = FileSet(
        MeshRef("m.ply", "0" * 64, 0.001), [Keypoint("a", [0.01, 0.0, 0.0]), Keypoint("b", [0, 0.02, 0])]
    )
    save_keypoints(fs, tmp_path / "kp.json")
    ks = load_keypoint_set(tmp_path / "kp.json")
    assert ks.names == ["a", "b"] and ks.sha256 == fs.sha256 and ks.scale_to_m == 0.001
    np.testing.assert_array_equal(ks.xyz, [[0.01, 0, 0], [0, 0.02, 0]])
    assert ks.mesh_path == tmp_path / "m.ply"


def test_degenerate_covariances_are_floored_and_good_ones_kept():
    good = np.array([[4.0, 1.0], [1.0, 2.0]])
    singular = np.array([[4.0, 2.0], [2.0, 1.0]])  # rank 1
    out, n = floor_covariances(np.stack([good, singular, np.zeros((2, 2))]))
    assert n == 2
    np.testing.assert_array_equal(out[0], good)
    for c in out[1:]:
        w = np.linalg.eigvalsh(c)
        assert w.min() == pytest.approx(COV_FLOOR_PX2)
    np.testing.assert_allclose(np.linalg.eigvalsh(out[1])[1], 5.0)  # the large axis is untouched
