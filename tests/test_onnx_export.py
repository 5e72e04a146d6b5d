"""ONNX export (nn_server/export.py, `keyloc export`) and the torch-free runtime (clients/onnx_predict.py,
`keyloc predict --runtime onnx`) of the two-stage estimator, held to the torch estimator (nn_server/two_stage/model.py).

The model is a tiny two-stage estimator fitted for FIT_STEPS steps per stage on the four renders it is tested on:
enough for the localiser to find the object and for keypoints about 1 px off, so that pose agreement is tested on
a well-posed problem (RANSAC's inliers clear-cut, poses within 1 cm), not on noise. Parity needs no training.

Tolerances (measured values in brackets): graph outputs 1e-4 absolute against fp32 torch [1e-5]; localiser boxes
1e-4 px [4e-5]; keypoints 1e-3 px against TwoStage.predict at t = 1 given the same box [2e-4]; covariances 1e-3
of their trace; poses 1e-4 in R and 1e-4 m in t against solve_pnp on the torch keypoints [2e-5]. The whole path,
each runtime with its own box, is held to 2e-2 px [1.4e-3 to 4e-3]: a box 1e-5 px off can move a crop pixel
across cv2.warpAffine's 1/32 px sampling grid by one grey level, and this tiny network's keypoints answer that
with up to 4e-3 px (the torch estimator's own sensitivity to its box, not an ONNX difference).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from tests.conftest import REPO

FIT_STEPS = 100
TINY = {
    "crop_size": 64,
    "localizer_hw": [60, 80],
    "keypoint_model": {"name": "cropnet", "stem": 8, "widths": [8, 16, 16], "decoder": 16},
    "localizer_model": {"name": "centernet", "stem": 8, "widths": [8, 8, 16], "decoder": 8},
    "keypoint_train": {"lr": 6e-3, "schedule": "constant", "warmup_frac": 0.0, "bf16": "off"},
    "localizer_train": {"lr": 6e-3, "schedule": "constant", "warmup_frac": 0.0, "bf16": "off"},
}
LOGIT_TOL = 1e-4
UV_TOL_PX = 1e-3
COV_REL_TOL = 1e-3
BOX_TOL_PX = 1e-4
E2E_UV_TOL_PX = 2e-2
# Poses from keypoints that differ by up to UV_TOL_PX: 1e-3 px at f = 300 px is 3e-6 rad per point, which PnP on
# an 8 cm object at 0.4 m amplifies about 10x in depth. Measured: 2e-7 in R, 2e-7 m in t.
POSE_R_TOL = 1e-4
POSE_T_TOL_M = 1e-4
CALIBRATION_SCALE = 2.5
BIN_SCALES = [4.0, 3.0, 2.0, 1.5]
TWO_STAGE_PNP = {"method": "epnp_iterative", "ransac": True, "ransac_px": 5.0, "refine": "lm"}


def _fit(m, frames) -> None:
    """FIT_STEPS steps of the localiser on the renders' true boxes, then FIT_STEPS of the keypoint network on
    the crops at the localiser's boxes: the crops the estimator then predicts on (median errors about 1 px, so
    RANSAC's inliers are clear-cut)."""
    from keyloc import affine as G
    from nn_server.two_stage.model import _images_to_tensor

    small, centres, sizes = [], [], []
    for f in frames:
        A = m.localizer_affine((f.image.shape[1], f.image.shape[0]))
        small.append(G.warp(f.image, A, m.config.localizer_hw))
        b = np.r_[G.apply_affine(A, f.box[:2]), G.apply_affine(A, f.box[2:])]
        centres.append([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])
        sizes.append([b[2] - b[0] + A[0, 0], b[3] - b[1] + A[1, 1]])
    lb = {
        "x": _images_to_tensor(m.loc, np.stack(small)),
        "centre": torch.tensor(centres, dtype=torch.float32),
        "size": torch.tensor(sizes, dtype=torch.float32),
        "present": torch.ones(len(small), dtype=torch.bool),
    }
    for _ in range(FIT_STEPS):
        m.loc.step(lb)
    crops, uvs = [], []
    for f in frames:
        crop, A = m.crop(f.image, m.localize(f.image, top_k=1)[0]["box"])
        crops.append(crop)
        uvs.append(G.apply_affine(A, f.uv))
    kb = {
        "x": _images_to_tensor(m.kp, np.stack(crops)),
        "uv": torch.tensor(np.stack(uvs)),
        "valid": torch.ones(len(crops), len(m.keypoint_names), dtype=torch.bool),
    }
    for _ in range(FIT_STEPS):
        m.kp.step(kb)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """Four 320x240 renders of the bundled object (PNG + camera), its keypoint set, a fitted and calibrated
    two-stage checkpoint and its `keyloc export` folder."""
    from clients.cli import main
    from clients.predictor import load_keypoint_set
    from keyloc.assets import default_object_path
    from keyloc.control.groundtruth import render_frame
    from keyloc.control.randomize import RandomizationConfig, for_mesh, sample_frame
    from keyloc.mesh import load_mesh
    from keyloc.render.renderer import Renderer
    from nn_server.two_stage.model import ObjectGeometry, TwoStage, TwoStageConfig
    from tests._control_common import write_keypoints

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("onnx")
    lm = load_mesh(default_object_path(), "m")
    kp_path = write_keypoints(tmp / "kp.json", lm, lm.mesh.vertices[::12])
    ks = load_keypoint_set(kp_path)
    cfg = for_mesh(RandomizationConfig(width=320, height=240, fx=300.0, fy=300.0, cx=159.5, cy=119.5,
                                       distance_range_m=(0.3, 0.45), rotation_mode="upright"), lm.mesh)  # fmt: skip
    (tmp / "images").mkdir()
    frames = []
    with Renderer(320, 240) as r:
        for i in range(4):
            fp = sample_frame(cfg, 5, i)
            gt = render_frame(r, fp, lm.mesh, ks.xyz)
            x, y, w, h = gt.instances[0].bbox_obj
            path = tmp / "images" / f"{i:06d}.png"
            cv2.imwrite(str(path), gt.rgb[:, :, ::-1])
            frames.append(SimpleNamespace(image=gt.rgb, path=path, K=fp.K_array(), uv=gt.instances[0].uv,
                                          box=np.array([x, y, x + w, y + h], float)))  # fmt: skip
    K = frames[0].K
    (tmp / "cam.json").write_text(json.dumps({"K": K.tolist(), "width": 320, "height": 240}))
    hull = np.asarray(lm.mesh.convex_hull.vertices, np.float64)
    geometry = ObjectGeometry(float(lm.mesh.scale), [0.0, 0.0, 0.0], float(lm.mesh.scale) / 2, hull.tolist())
    m = TwoStage(TwoStageConfig.from_dict(TINY), ks.names, ks.sha256, ks.xyz, geometry)
    _fit(m, frames)
    # per-score-bin scales (what the demo fits), edges at the quartiles of one render's scores so that the
    # keypoints fall in different bins; the global scale is what applies without bins
    q = np.quantile(m.predict(frames[0].image, t=1)["score"], [0.25, 0.5, 0.75]).tolist()
    m.kp.calibration = {"scales": {"softmax": CALIBRATION_SCALE},
                        "softmax_bins": {"edges": q, "scales": BIN_SCALES, "global": CALIBRATION_SCALE}}  # fmt: skip
    m.kp.calibration["pose_confidence"] = _pose_confidence()
    m.save(tmp / "model.pt")
    assert main(["export", "--model", str(tmp / "model.pt"), "--out", str(tmp / "onnx")]) == 0
    return SimpleNamespace(tmp=tmp, model=m, keypoints=ks, kp_path=kp_path, frames=frames, K=K,
                           onnx=tmp / "onnx", mesh=lm)  # fmt: skip


def _pose_confidence() -> dict:
    """Pose-confidence parameters fitted on synthetic validation statistics (a spread score: 3 wrong poses)."""
    from keyloc.convert.confidence import fit_pose_confidence

    rng = np.random.default_rng(3)
    stats = [
        {"chi2": 1.0, "dof": 14, "p_value": 0.5, "n_inliers": 10, "inlier_fraction": 0.9,
         "localizer_score": 0.9, "pose_spread": float(sp)}
        for sp in np.exp(rng.normal(np.log(0.03), 0.4, 40))
    ] + [
        {"chi2": 1.0, "dof": 14, "p_value": 0.5, "n_inliers": 10, "inlier_fraction": 0.9,
         "localizer_score": 0.9, "pose_spread": 0.2}
    ] * 3  # fmt: skip
    return fit_pose_confidence(stats, [True] * 40 + [False] * 3, 0.05, fitted_on="synthetic")


def _onnx_model(fitted):
    from clients.onnx_predict import OnnxTwoStage

    return OnnxTwoStage.load(fitted.onnx, threads=1)


# ------------------------------------------------------------------------------------------------- export


def test_export_writes_three_graphs_and_a_manifest_with_the_models_rules(fitted):
    import onnx

    m, man = fitted.model, json.loads((fitted.onnx / "keyloc_onnx.json").read_text())
    assert (man["format"], man["version"]) == ("keyloc.onnx", 1)
    for key, name in (("localizer", "localizer.onnx"), ("keypoints_prefix", "keypoints_prefix.onnx"),
                      ("keypoints_head", "keypoints_head.onnx")):  # fmt: skip
        assert man["files"][key]["path"] == name
        onnx.checker.check_model(onnx.load(str(fitted.onnx / name)), full_check=True)
    assert man["keypoints"]["sha256"] == fitted.keypoints.sha256
    assert man["keypoints"]["names"] == fitted.keypoints.names
    np.testing.assert_array_equal(man["keypoints"]["xyz_m"], fitted.keypoints.xyz)
    assert man["geometry"]["hull_m"] == m.geometry.hull_m
    assert man["crop"]["size"] == 64 and man["crop"]["side_scale"] == m.config.side_scale
    assert man["localizer"]["input_hw"] == [60, 80] and man["localizer"]["min_score"] == m.config.min_score
    assert man["keypoint_network"]["heatmap_stride"] == m.kp.heatmap.stride
    assert man["keypoint_network"]["head"]["inputs"]["mask"] == ["t", 16, 32, 32]
    assert man["dropout"]["p"] == m.kp.model.dropout.p
    assert man["decoder"]["name"] == m.config.decoder
    assert man["covariance"]["calibration_scale"] == CALIBRATION_SCALE
    bins = m.kp.calibration["softmax_bins"]
    assert man["covariance"]["calibration_bins"] == {"edges": bins["edges"], "scales": BIN_SCALES}
    assert max(man["check"]["max_abs_diff"].values()) <= LOGIT_TOL


def test_onnxruntime_logits_equal_fp32_torch_on_random_inputs_with_torchs_own_dropout_masks(fitted):
    """Both networks: the localiser's three outputs, and the keypoint head's logits for the deterministic pass
    (mask of ones) and for t = 4 MC passes whose masks are the very ones torch's MCDropout draws
    (mc_forward's per-pass generators), written as keep / (1 - p)."""
    from nn_server.uncertainty.mc_dropout import deterministic_forward, mc_forward, pass_generator

    m, om = fitted.model, _onnx_model(fitted)
    rng = np.random.default_rng(7)
    x = rng.random((1, 3, 60, 80), dtype=np.float32)
    ref = m.loc.forward_eval(torch.from_numpy(x), bf16=False)
    got = dict(zip(("heat", "offset", "size"), om.sessions["localizer"].run(None, {"image": x})))
    for k in got:
        assert np.abs(got[k] - ref[k].numpy()).max() <= LOGIT_TOL, k
    crop = rng.random((1, 3, 64, 64), dtype=np.float32)
    (feats,) = om.sessions["keypoints_prefix"].run(None, {"crop": crop})
    head = om.sessions["keypoints_head"]
    det = deterministic_forward(m.kp.model, torch.from_numpy(crop), bf16=False).heatmaps[:, 0].numpy()
    ones = np.ones((1, *feats.shape[1:]), np.float32)
    assert np.abs(head.run(None, {"features": feats, "mask": ones})[0] - det).max() <= LOGIT_TOL
    p, t, seed = m.kp.model.dropout.p, 4, 3
    mc = mc_forward(m.kp.model, torch.from_numpy(crop), t=t, seed=seed, bf16=False).heatmaps[:, 0].numpy()
    keep = [
        torch.bernoulli(torch.full(feats.shape, 1.0 - p), generator=pass_generator(seed, i)) for i in range(t)
    ]
    mask = (torch.cat(keep) / (1.0 - p)).numpy()
    logits = head.run(None, {"features": feats, "mask": mask})[0]
    assert logits.shape == mc.shape == (t, 12, 32, 32)
    diff = np.abs(logits - mc).max()
    print(f"random inputs: max |onnx - torch| localiser {max(np.abs(got[k] - ref[k].numpy()).max() for k in got):.2e}, "
          f"keypoint logits t=1 {np.abs(head.run(None, {'features': feats, 'mask': ones})[0] - det).max():.2e}, "
          f"t={t} with torch's masks {diff:.2e}")  # fmt: skip
    assert diff <= LOGIT_TOL, diff
    assert np.abs(mc[0] - mc[1]).max() > 100 * LOGIT_TOL  # the passes do differ: the masks matter


def test_onnxruntime_logits_equal_fp32_torch_on_a_render(fitted):
    from keyloc.affine import warp
    from keyloc.formats.onnx import to_nchw

    m, om = fitted.model, _onnx_model(fitted)
    f = fitted.frames[1]
    small = om.localizer_affine((320, 240))
    x = to_nchw(warp(f.image, small, (60, 80)))
    ref = m.loc.forward_eval(torch.from_numpy(x), bf16=False)
    got = dict(zip(("heat", "offset", "size"), om.sessions["localizer"].run(None, {"image": x})))
    loc_diff = max(float(np.abs(got[k] - ref[k].numpy()).max()) for k in got)
    crop, _ = m.crop(f.image, f.box)
    ref_logits = m.keypoints_in_crop(crop, t=1)["logits"]
    logits = om.logits(crop, t=1)
    kp_diff = float(np.abs(logits - ref_logits).max())
    print(f"render: max |onnx - torch| localiser {loc_diff:.2e}, keypoint logits {kp_diff:.2e}")
    assert loc_diff <= LOGIT_TOL and kp_diff <= LOGIT_TOL
    assert np.ptp(ref_logits) > 1.0  # a fitted map, not a flat one


# ------------------------------------------------------------------------------------------------- rules


def test_the_numpy_rules_equal_their_torch_twins_and_both_runtimes_share_the_rest(fitted):
    """Both runtimes take the crop rule, the localiser's resize, the three decoders and the mixture covariance
    from keyloc (affine.py, decode.py): the same crops and affines through both estimators' wrappers. The
    numpy localiser decode equals the torch one (nets.centernet.decode_centres), and the softargmax decoder
    the differentiable torch soft_argmax (float32) of nn_server.heatmaps."""
    from keyloc import decode as D
    from keyloc.affine import warp
    from keyloc.formats.onnx import to_nchw
    from nn_server.heatmaps import soft_argmax
    from nn_server.nets.centernet import decode_centres
    from nn_server.two_stage import model as two_stage
    from nn_server.uncertainty import calibration, covariance

    m, om = fitted.model, _onnx_model(fitted)
    img = fitted.frames[0].image
    for box in ([100.3, 80.2, 180.7, 150.1], [-20.0, -5.5, 40.0, 60.0], [300.0, 200.0, 330.0, 250.0],
                [10.0, 10.0, 14.0, 12.0], [0.0, 0.0, 319.0, 239.0]):  # fmt: skip
        a, A = m.crop(img, np.array(box))
        b, B = om.crop(img, np.array(box))
        assert np.array_equal(a, b) and np.array_equal(A, B), box
    A = m.localizer_affine((320, 240))
    np.testing.assert_array_equal(om.localizer_affine((320, 240)), A)
    x = to_nchw(warp(img, A, (60, 80)))
    names = ("heat", "offset", "size")
    out = {k: torch.from_numpy(v) for k, v in zip(names, om.sessions["localizer"].run(None, {"image": x}))}
    ref = decode_centres(out, 5)[0]
    got = D.decode_centres(out["heat"][0].numpy(), out["offset"][0].numpy(), out["size"][0].numpy(), 5)
    np.testing.assert_allclose(np.array(got), np.array(ref), rtol=1e-6, atol=1e-6)
    crop, _ = om.crop(img, fitted.frames[0].box)
    logits = om.logits(crop, t=6, seed=1)
    uv, _ = D.decode_softmax(logits, 2, "softargmax")
    np.testing.assert_allclose(soft_argmax(torch.from_numpy(logits), 2).numpy(), uv, rtol=0, atol=1e-3)
    # one function each, not copies: the torch side's names are keyloc's
    assert two_stage.decode_softmax is D.decode_softmax and two_stage.DECODERS is D.DECODERS
    assert covariance.softmax_mixture is D.softmax_mixture and calibration.binned_scale is D.binned_scale


def test_dropout_masks_follow_the_documented_convention(fitted):
    from keyloc.formats.onnx import dropout_masks

    p = fitted.model.kp.model.dropout.p
    mk = dropout_masks(50, (16, 32, 32), p, seed=4)
    assert mk.dtype == np.float32 and set(np.unique(mk)) == {0.0, np.float32(1.0 / (1.0 - p))}
    assert abs(float((mk == 0).mean()) - p) < 0.01  # 819 200 draws: the drop fraction is p within 0.01
    np.testing.assert_array_equal(mk, dropout_masks(50, (16, 32, 32), p, seed=4))


# ------------------------------------------------------------------------------------------------- predict


def _torch_reference(fitted, image: np.ndarray, box) -> tuple[dict, object, np.ndarray]:
    """TwoStage.predict at t = 1 (with `box`, or its own localiser's when None) and the two-stage PnP on its
    keypoints, in this process: the service path's computation without the sockets."""
    from clients.predictor import floor_covariances
    from keyloc.convert.pnp import select_keypoints, solve_pnp

    r = fitted.model.predict(image, box=None if box is None else np.asarray(box), t=1)
    used = select_keypoints(r["uv"], r["score"], 0.0, (320, 240))
    cov, _ = floor_covariances(r["cov"][used])
    pose = solve_pnp(fitted.keypoints.xyz[used], r["uv"][used], fitted.K, cov=cov, **TWO_STAGE_PNP)
    return r, pose, used


def _arrays(res: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    kps = res["keypoints"]
    return (np.array([k["uv"] for k in kps]), np.array([k["cov"] for k in kps]),
            np.array([k["score"] for k in kps]))  # fmt: skip


def _poses_agree(name: str, p: dict, R: np.ndarray, t: np.ndarray, inliers: list[int]) -> None:
    """A result's pose equals (R, t) with the same RANSAC inliers, within POSE_R_TOL and POSE_T_TOL_M."""
    dR = np.abs(np.array(p["R"]) - R).max()
    dt = np.abs(np.array(p["t"]) - t).max()
    print(f"{name}: pose |dR| {dR:.1e}, |dt| {dt:.1e} m, inliers {len(inliers)}")
    assert p["inliers"] == inliers
    assert dR <= POSE_R_TOL and dt <= POSE_T_TOL_M


def test_predict_runtime_onnx_imports_no_torch_and_matches_the_torch_estimator(fitted):
    """`keyloc predict --runtime onnx` on the render folder in a fresh interpreter: torch is never imported, and
    on every image

    - the localiser's box equals the torch localiser's within BOX_TOL_PX;
    - keypoints, covariances and scores equal TwoStage.predict's at that box within UV_TOL_PX (the same crop);
    - the pose is the two-stage solve_pnp of those keypoints, exactly, and equals the torch keypoints' pose;
    - the whole path (each runtime with its own box) agrees within E2E_UV_TOL_PX.
    """
    from clients.predictor import floor_covariances
    from keyloc.convert.pnp import select_keypoints, solve_pnp

    out = fitted.tmp / "pred_onnx"
    argv = ["predict", "--runtime", "onnx", "--model", str(fitted.onnx), "--image", str(fitted.tmp / "images"),
            "--camera", str(fitted.tmp / "cam.json"), "--keypoints", str(fitted.kp_path), "--out", str(out),
            "--mc", "1"]  # fmt: skip
    code = (
        "import sys\nfrom clients.cli import main\nrc = main(sys.argv[1:])\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith(('torch.', 'nn_server')))\n"
        "print('IMPORTED', bad)\nsys.exit(rc)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert "IMPORTED []" in proc.stdout, proc.stdout + proc.stderr[-3000:]
    assert proc.returncode == 0, proc.stderr[-3000:]
    for f in fitted.frames:
        res = json.loads((out / f"{f.path.stem}.json").read_text())
        image = cv2.imread(str(f.path))[:, :, ::-1].copy()
        assert res["found"] and res["box_source"] == "localizer"
        e2e, _, _ = _torch_reference(fitted, image, None)
        box_diff = np.abs(np.array(res["box"]) - e2e["box"]).max()
        ref, pose, used = _torch_reference(fitted, image, res["box"])
        uv, cov, score = _arrays(res)
        uv_diff, e2e_diff = np.abs(uv - ref["uv"]).max(), np.abs(uv - e2e["uv"]).max()
        scale = np.trace(ref["cov"], axis1=1, axis2=2)[:, None, None]
        cov_rel = (np.abs(cov - ref["cov"]) / scale).max()
        print(f"{f.path.name}: box {box_diff:.1e} px; at that box uv {uv_diff:.1e} px, cov {cov_rel:.1e} of "
              f"the trace; whole path uv {e2e_diff:.1e} px")  # fmt: skip
        assert box_diff <= BOX_TOL_PX
        assert uv_diff <= UV_TOL_PX and e2e_diff <= E2E_UV_TOL_PX
        assert cov_rel <= COV_REL_TOL  # relative: the fitted maps are wide (traces of 10^2-10^3 px^2)
        np.testing.assert_allclose(score, ref["score"], rtol=0, atol=1e-4)
        assert res["covariance"] == {"method": "softmax", "calibrated": True, "scale": ref["cov_scale"].tolist(),
                                     "t": 1, "seed": 0, "units": "px^2, image frame"}  # fmt: skip
        assert len(set(ref["cov_scale"].tolist())) >= 2  # the keypoints fall in different bins
        p = res["pose"]
        assert p["method"] == "ransac+epnp_iterative+lm" and p["success"] and pose.success
        # the same PnP: the two-stage solve_pnp on the result's own keypoints gives its pose exactly
        own_used = select_keypoints(uv, score, 0.0, (320, 240))
        own = solve_pnp(fitted.keypoints.xyz[own_used], uv[own_used], fitted.K,
                        cov=floor_covariances(cov[own_used])[0], **TWO_STAGE_PNP)  # fmt: skip
        np.testing.assert_array_equal(p["R"], own.R)
        np.testing.assert_array_equal(p["t"], own.t)
        assert p["inliers"] == [int(own_used[i]) for i in own.inliers]
        _poses_agree(f.path.name, p, pose.R, pose.t, [int(used[i]) for i in pose.inliers])


def test_onnx_and_service_runtimes_write_the_same_result(fitted, scene_service, nn_service):
    """One render through `keyloc predict` both ways, each with its own localiser (same PnP flags): the same
    keys, keypoints within UV_TOL_PX, the same pose. The render is one whose two boxes give the same crop
    (asserted): elsewhere the boxes' 1e-5 px difference can move a crop pixel (module doc)."""
    from clients.cli import main
    from clients.onnx_predict import OnnxTwoStage

    f = fitted.frames[2]
    common = ["--image", str(f.path), "--camera", str(fitted.tmp / "cam.json"), "--keypoints",
              str(fitted.kp_path), "--mc", "1", "--pnp", "ransac+epnp_iterative+lm", "--ransac-px", "5",
              "--min-score", "0"]  # fmt: skip
    a, b = fitted.tmp / "svc.json", fitted.tmp / "onnx.json"
    assert main(["predict", "--model", str(fitted.tmp / "model.pt"), "--out", str(a), *common,
                 "--scene", scene_service, "--nn", nn_service]) == 0  # fmt: skip
    assert main(["predict", "--runtime", "onnx", "--model", str(fitted.onnx), "--out", str(b), *common]) == 0
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    assert set(ra) == set(rb) and set(ra["pose"]) == set(rb["pose"])
    assert set(ra["keypoints"][0]) == set(rb["keypoints"][0])
    same_crop = np.array_equal(fitted.model.crop(f.image, np.array(ra["box"]))[0],
                               OnnxTwoStage.load(fitted.onnx).crop(f.image, np.array(rb["box"]))[0])  # fmt: skip
    assert same_crop
    assert np.abs(_arrays(ra)[0] - _arrays(rb)[0]).max() <= UV_TOL_PX
    assert ra["pose"]["success"] and rb["pose"]["success"]
    # both runtimes decide with the checkpoint's fitted pose confidence (the export carries it)
    for key in ("fitted", "threshold", "score_kind"):
        if key in ra["confidence"]:
            assert ra["confidence"][key] == rb["confidence"][key], key
    assert ra["confidence"]["fitted"] is True and ra["confidence"]["valid"] == rb["confidence"]["valid"]
    _poses_agree(
        f.path.name, rb["pose"], np.array(ra["pose"]["R"]), np.array(ra["pose"]["t"]), ra["pose"]["inliers"]
    )


def test_mc_passes_and_not_found(fitted, tmp_path):
    """t = 20 MC passes with numpy's masks: other draws than torch's, from the same distribution, so the
    covariances are within 20 % of torch's t = 20 ones (measured: 8 %) and the keypoints within 5 px (two seeds
    differ by up to 4 px); a localiser score below min_score: found False with the torch estimator's reason,
    exit 2."""
    import dataclasses
    import shutil

    from clients.cli import main
    from clients.onnx_predict import OnnxPredictor
    from clients.predictor import PredictConfig
    from keyloc.camera import load_camera

    cam = load_camera(fitted.tmp / "cam.json")
    img = fitted.frames[3].image
    with OnnxPredictor(fitted.onnx, fitted.keypoints, PredictConfig(mc=20)) as pr:
        r20 = pr.predict(img, cam)
    assert r20["covariance"]["t"] == 20 and r20["pose"]["success"]
    uv, cov, _ = _arrays(r20)
    ref = fitted.model.predict(img, box=np.array(r20["box"]), t=20, seed=0)
    # uncalibrated: the two draws' scores may fall in different calibration bins
    own = np.trace(cov, axis1=1, axis2=2) / np.asarray(r20["covariance"]["scale"])
    ratio = own / (np.trace(ref["cov"], axis1=1, axis2=2) / ref["cov_scale"])
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio
    assert np.abs(uv - ref["uv"]).max() < 5.0
    assert np.abs(uv - ref["uv"]).max() > 1e-2  # numpy's masks are not torch's: a different draw

    # min_score above every peak: copy the export with a higher threshold in the manifest
    high = tmp_path / "high"
    shutil.copytree(fitted.onnx, high)
    man = json.loads((high / "keyloc_onnx.json").read_text())
    man["localizer"]["min_score"] = 0.999
    (high / "keyloc_onnx.json").write_text(json.dumps(man))
    m = fitted.model
    ref_cfg = m.config
    m.config = dataclasses.replace(ref_cfg, min_score=0.999)
    try:
        ref = m.predict(img, t=1)
    finally:
        m.config = ref_cfg
    out = tmp_path / "nf.json"
    rc = main(["predict", "--runtime", "onnx", "--model", str(high), "--image", str(fitted.frames[3].path),
               "--camera", str(fitted.tmp / "cam.json"), "--keypoints", str(fitted.kp_path), "--out", str(out)])  # fmt: skip
    res = json.loads(out.read_text())
    assert rc == 2 and not ref["found"]
    assert res["found"] is False and res["reason"] == ref["reason"] and res["keypoints"] == []
    assert res["pose"]["success"] is False and res["pose"]["notes"] == [ref["reason"]]


def test_without_score_bins_the_global_calibration_scale_applies(fitted, tmp_path):
    """An export whose checkpoint had only the global scale (calibration_bins null): covariances times
    calibration_scale, as TwoStage.predict computes them with that calibration."""
    import shutil

    from clients.onnx_predict import OnnxTwoStage

    d = tmp_path / "global"
    shutil.copytree(fitted.onnx, d)
    man = json.loads((d / "keyloc_onnx.json").read_text())
    man["covariance"]["calibration_bins"] = None
    (d / "keyloc_onnx.json").write_text(json.dumps(man))
    m, f = fitted.model, fitted.frames[1]
    saved = m.kp.calibration
    m.kp.calibration = {"scales": {"softmax": CALIBRATION_SCALE}}
    try:
        ref = m.predict(f.image, box=f.box, t=1)
    finally:
        m.kp.calibration = saved
    got = OnnxTwoStage.load(d, threads=1).predict(f.image, box=f.box, t=1)
    assert got["cov_scale"] == ref["cov_scale"] == CALIBRATION_SCALE
    np.testing.assert_allclose(got["cov"], ref["cov"], rtol=1e-3)


# ------------------------------------------------------------------------------------------------- bad input


def _predict_onnx_argv(fitted, model_dir: Path, kp: Path | None = None) -> list[str]:
    return ["predict", "--runtime", "onnx", "--model", str(model_dir), "--image", str(fitted.frames[0].path),
            "--camera", str(fitted.tmp / "cam.json"), "--keypoints", str(kp or fitted.kp_path),
            "--out", str(model_dir.parent / "bad.json")]  # fmt: skip


def _one_line_error(capsys, rc: int) -> str:
    err = capsys.readouterr().err.strip()
    assert rc == 1 and err and "\n" not in err, err
    return err


def test_bad_export_folders_stop_with_one_line_naming_the_file(fitted, tmp_path, capsys):
    import hashlib
    import shutil

    from clients.cli import main
    from tests._control_common import write_keypoints

    def copy(name: str) -> Path:
        d = tmp_path / name / "onnx"
        shutil.copytree(fitted.onnx, d)
        return d

    # another keypoint set
    other = write_keypoints(tmp_path / "other_kp.json", fitted.mesh, fitted.mesh.mesh.vertices[::10])
    err = _one_line_error(capsys, main(_predict_onnx_argv(fitted, fitted.onnx, other)))
    assert "keyloc_onnx.json" in err and "keypoints.sha256" in err and str(other) in err

    d = copy("missing")
    (d / "keypoints_head.onnx").unlink()
    err = _one_line_error(capsys, main(_predict_onnx_argv(fitted, d)))
    assert str(d / "keypoints_head.onnx") in err and "no such file" in err

    d = copy("corrupt")
    data = (d / "localizer.onnx").read_bytes()
    (d / "localizer.onnx").write_bytes(data[: len(data) // 2])
    err = _one_line_error(capsys, main(_predict_onnx_argv(fitted, d)))
    assert str(d / "localizer.onnx") in err and "sha256" in err

    # corrupt, and the manifest's checksum updated to match: onnxruntime's refusal, still naming the file
    man = json.loads((d / "keyloc_onnx.json").read_text())
    man["files"]["localizer"]["sha256"] = hashlib.sha256((d / "localizer.onnx").read_bytes()).hexdigest()
    (d / "keyloc_onnx.json").write_text(json.dumps(man))
    err = _one_line_error(capsys, main(_predict_onnx_argv(fitted, d)))
    assert str(d / "localizer.onnx") in err and "onnxruntime cannot load it" in err

    d = copy("manifest")
    (d / "keyloc_onnx.json").write_text("{not json")
    err = _one_line_error(capsys, main(_predict_onnx_argv(fitted, d)))
    assert str(d / "keyloc_onnx.json") in err

    man = json.loads((fitted.onnx / "keyloc_onnx.json").read_text())
    del man["crop"]["side_scale"]
    (d / "keyloc_onnx.json").write_text(json.dumps(man))
    err = _one_line_error(capsys, main(_predict_onnx_argv(fitted, d)))
    assert str(d / "keyloc_onnx.json") in err and "crop.side_scale" in err

    err = _one_line_error(capsys, main(_predict_onnx_argv(fitted, fitted.tmp / "model.pt")))
    assert str(fitted.tmp / "model.pt") in err and "keyloc export" in err


def test_export_refuses_what_is_not_a_two_stage_checkpoint(fitted, tmp_path, capsys):
    from clients.cli import main

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    err = _one_line_error(capsys, main(["export", "--model", str(junk), "--out", str(tmp_path / "o")]))
    assert str(junk) in err
    single = tmp_path / "single.pt"
    fitted.model.kp.save(single)  # a keypoint-stage checkpoint alone: no localiser
    err = _one_line_error(capsys, main(["export", "--model", str(single), "--out", str(tmp_path / "o")]))
    assert str(single) in err and "two-stage" in err


def test_the_latency_benchmarks_loop_runs_on_the_exported_model(fitted, monkeypatch):
    """bench/onnx_predict.py's measure() (its --quick mode is left out of test_bench_quick.py: the export's
    imports make it slow), one pair on this file's model: finite positive latencies for both paths."""
    import importlib.util

    from keyloc.camera import load_camera

    monkeypatch.syspath_prepend(str(REPO / "bench"))  # the bench scripts import their _common module by name
    spec = importlib.util.spec_from_file_location("bench_onnx_predict", REPO / "bench" / "onnx_predict.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    cam = load_camera(fitted.tmp / "cam.json")
    on, tb, ratio = bench.measure(
        fitted.model, fitted.keypoints, fitted.frames[0].image, cam, fitted.onnx, 1, 1
    )
    assert on > 0 and tb > 0 and np.isfinite(ratio) and ratio > 0


def test_the_export_carries_the_fitted_pose_confidence_and_a_bad_one_is_one_line(fitted, tmp_path):
    import shutil

    from clients.onnx_predict import MANIFEST, OnnxModelError, OnnxPredictor

    man = json.loads((fitted.onnx / MANIFEST).read_text())
    assert man["pose_confidence"] == json.loads(json.dumps(_pose_confidence()))
    with OnnxPredictor(fitted.onnx, fitted.keypoints) as pred:
        assert pred.confidence_params["threshold"] == man["pose_confidence"]["threshold"]
    bad = tmp_path / "onnx"
    shutil.copytree(fitted.onnx, bad)
    man["pose_confidence"]["threshold"] = "high"
    (bad / MANIFEST).write_text(json.dumps(man))
    with pytest.raises(OnnxModelError, match=r"keyloc_onnx.json: pose_confidence.threshold"):
        OnnxPredictor(bad, fitted.keypoints)


def test_the_onnx_runtime_runs_the_refine_pass_the_checkpoint_chose(fitted, tmp_path):
    """keyloc_onnx.json pose.refine true: the second pass crops at the box of the first pose (box_source
    "pose"), as the service Predictor does; PredictConfig(refine=False) overrides it."""
    import shutil

    from clients.onnx_predict import MANIFEST, OnnxPredictor
    from clients.predictor import PredictConfig
    from keyloc.camera import load_camera

    folder = tmp_path / "onnx"
    shutil.copytree(fitted.onnx, folder)
    man = json.loads((folder / MANIFEST).read_text())
    man["pose"]["refine"] = True
    (folder / MANIFEST).write_text(json.dumps(man))
    cam = load_camera(fitted.tmp / "cam.json")
    img = fitted.frames[2].image
    with OnnxPredictor(folder, fitted.keypoints, PredictConfig(mc=1)) as pr:
        assert pr.config.refine is True
        res = pr.predict(img, cam)
    assert res["pose"]["success"] and res["box_source"] == "pose"
    with OnnxPredictor(folder, fitted.keypoints, PredictConfig(mc=1, refine=False)) as pr:
        assert pr.predict(img, cam)["box_source"] == "localizer"


def test_export_refuses_a_non_empty_out_folder_without_overwrite(fitted, tmp_path, capsys):
    from clients.cli import main

    out = tmp_path / "onnx"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["export", "--model", str(fitted.tmp / "model.pt"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"keyloc export: --out {out} exists; pass --overwrite to replace it"
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
