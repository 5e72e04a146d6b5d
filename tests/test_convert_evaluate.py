"""evaluate.py: the aggregates equal the scoring library called directly on the same estimates."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from clients.evaluate_report import write_outputs
from keyloc.convert.pnp import solve_pnp
from keyloc.convert.refine import so3_exp
from keyloc.convert.symmetry import identity_only
from keyloc.score import keypoint_error as ke
from keyloc.score import pose_error as pe
from keyloc.score.evaluate import (
    ObjectModel,
    Run,
    TargetRecord,
    aggregate,
    bop_estimates,
)
from keyloc.score.recall import BopScene, GtInstance, Model, average_recall

K = np.array([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])
W, H = 320, 240


@pytest.fixture(scope="module")
def synthetic_run():
    box = trimesh.creation.box(extents=(0.08, 0.05, 0.03))
    rng = np.random.default_rng(0)
    kp3d = np.asarray(box.vertices, float) * 0.9 + rng.normal(0, 0.002, (8, 3))
    model = Model(
        pts=np.asarray(box.vertices, float),
        diameter=pe.model_diameter(box.vertices),
        syms=identity_only(),
        faces=np.asarray(box.faces),
    )
    obj = ObjectModel(model, False, kp3d, np.asarray(box.faces), np.asarray(box.vertices, float))
    run = Run("synthetic/epnp_iterative", {"pnp": "epnp_iterative"})
    gt = {}
    for i in range(8):
        R = so3_exp(rng.normal(size=3))
        t = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), rng.uniform(0.4, 0.6)])
        uv_gt, _ = cv2.projectPoints(kp3d, cv2.Rodrigues(R)[0], t, K, None)
        uv_gt = uv_gt.reshape(-1, 2)
        sigma = 0.5 + 3.0 * (i % 3)  # some targets much worse than others
        uv = uv_gt + rng.normal(0, sigma, uv_gt.shape)
        if i == 5:
            uv[:] = np.nan  # a frame where the network found nothing: PnP cannot run
        cov = np.tile(np.eye(2) * sigma**2, (8, 1, 1))
        used = np.isfinite(uv).all(axis=1)
        if used.sum() >= 4:
            pose = solve_pnp(kp3d[used], uv[used], K, cov=cov[used]).to_json()
            pose["inliers"] = [int(np.flatnonzero(used)[j]) for j in pose["inliers"]]
        else:
            pose = {
                "success": False,
                "R": None,
                "t": None,
                "inliers": [],
                "cov6": None,
                "method": "epnp_iterative",
            }
        uv_m = pe.project_pts(model.pts, K, R, t)
        bbox = np.array([uv_m[:, 0].min(), uv_m[:, 1].min(), np.ptp(uv_m[:, 0]), np.ptp(uv_m[:, 1])])
        vis = np.where(rng.random(8) < 0.7, 3, 1)
        run.records.append(
            TargetRecord(
                scene_id=1,
                im_id=i,
                obj_id=1,
                gt_id=0,
                K=K,
                width=W,
                height=H,
                R_gt=R,
                t_gt=t,
                uv_gt=uv_gt,
                vis=vis,
                bbox_obj=bbox,
                px_count_all=float(bbox[2] * bbox[3]),
                uv_pred=uv,
                cov_pred=cov,
                score=np.full(8, 0.9 - 0.05 * i),
                used=used,
                pose=pose,
                time_s=0.01,
            )
        )
        gt[i] = [GtInstance(1, R, t, 1.0)]
    scenes = {1: BopScene(gt=gt, K={i: K for i in gt}, width=W, height=H)}
    targets = [{"scene_id": 1, "im_id": i, "obj_id": 1, "inst_count": 1} for i in gt]
    result = aggregate(run, {1: obj}, targets, scenes)
    return run, obj, targets, scenes, result


def test_pose_errors_and_recalls_equal_the_library(synthetic_run):
    run, obj, _, _, result = synthetic_run
    agg = result["aggregate"]
    ok = [r for r in run.records if r.success]
    assert agg["n_targets"] == 8 and agg["n_success"] == len(ok) == 7
    add = [pe.add(*r.Rt(), r.R_gt, r.t_gt, obj.model.pts) for r in ok]
    re = [pe.re(r.Rt()[0], r.R_gt) for r in ok]
    assert agg["errors"]["add_m"]["mean"] == pytest.approx(np.mean(add), rel=1e-12)
    assert agg["errors"]["add_m"]["median"] == pytest.approx(np.median(add), rel=1e-12)
    assert agg["errors"]["re_deg"]["mean"] == pytest.approx(np.mean(re), rel=1e-12)
    correct = sum(pe.bop_correct(a, obj.model.diameter) for a in add)
    assert agg["recall"]["add_0.1d"] == pytest.approx(correct / 8)  # the failed frame counts as a miss
    iou = [pe.iou_silhouette(*r.Rt(), r.R_gt, r.t_gt, K, obj.vertices_for_iou, obj.faces_for_iou) for r in ok]
    assert agg["errors"]["iou"]["mean"] == pytest.approx(np.mean(iou), rel=1e-12)


def test_keypoint_metrics_equal_the_library_on_the_stacked_frames(synthetic_run):
    run, _, _, _, result = synthetic_run
    k = result["aggregate"]["keypoints"]
    uv_p = np.stack([r.uv_pred for r in run.records])
    uv_g = np.stack([r.uv_gt for r in run.records])
    cov = np.stack([r.cov_pred for r in run.records])
    p = ke.pck_bbox(
        uv_p, uv_g, np.stack([r.bbox_obj for r in run.records]), W, H, np.stack([r.vis for r in run.records])
    )
    assert k["pck_bbox005"] == pytest.approx(p["pck"], rel=1e-12)
    assert k["pck_bbox005_visible"] == pytest.approx(p["pck_visible"], rel=1e-12)
    np.testing.assert_allclose(k["pck_at_c"]["pck"], ke.pck_at_thresholds(uv_p, uv_g, W, H), rtol=1e-12)
    np.testing.assert_allclose(
        k["precision_at_s"]["chi2"], ke.precision_at_s(uv_p, cov, uv_g, W, H), rtol=1e-12
    )
    auc = ke.dream_pck_auc(uv_p.reshape(-1, 2), uv_g.reshape(-1, 2), W, H)["l2_error_auc"]
    assert k["dream_pck_auc"] == pytest.approx(auc, rel=1e-12)


def test_bop_ar_equals_the_library(synthetic_run):
    run, obj, targets, scenes, result = synthetic_run
    ar = average_recall(bop_estimates(run.records), targets, scenes, {1: obj.model})
    assert result["aggregate"]["bop19"]["ar_mssd"] == pytest.approx(ar["ar_mssd"], rel=1e-12)
    assert result["aggregate"]["bop19"]["ar_mspd"] == pytest.approx(ar["ar_mspd"], rel=1e-12)


def test_outputs_are_written_and_metrics_json_is_strict_json(synthetic_run, tmp_path):
    run, _, _, _, result = synthetic_run
    metrics = {
        "dataset": "synthetic",
        "split": "test",
        "n_targets": 8,
        "obj_ids": [1],
        "keypoints": "kp.json",
        "diameters_m": [0.1],
        "runs": {run.label: result},
    }
    written = write_outputs(tmp_path, metrics, [run])
    names = {p.name for p in written}
    assert {
        "metrics.json",
        "estimates.csv",
        "report.md",
        "pck_at_c.png",
        "precision_at_s.png",
        "add_accuracy.png",
    } <= names
    m = json.loads((tmp_path / "metrics.json").read_text())  # would fail on NaN (allow_nan=False)
    assert m["runs"][run.label]["aggregate"]["n_success"] == 7
    lines = (tmp_path / "estimates.csv").read_text().strip().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(lines) == 1 + 7
    report = (tmp_path / "report.md").read_text()
    assert "Table 5.9" in report and "Table 5.10" in report and run.label in report
