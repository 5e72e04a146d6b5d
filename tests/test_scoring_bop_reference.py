"""keyloc's pose errors against bop_toolkit's own numbers on real LM-O data (shared/data/bop_toolkit_vectors).

Every per-estimate error in the reference CSVs (computed by bop_toolkit_lib.pose_error at commit cea62d6 on
models_eval, in mm) is reproduced within |Δ| ≤ 1e-6·|ref| + 1e-5 in the CSV's units, for MegaPose's estimates
and for the GT written as estimates. keyloc computes in metres; the comparison converts at the boundary.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from keyloc.convert.symmetry import has_symmetries, load_models_info, symmetry_transformations
from keyloc.formats import bop_csv
from keyloc.score import pose_error as pe
from keyloc.score import recall as rc

MEGAPOSE = "cnos-fastsammegapose_lmo-test_16ab01bd-f020-4194-9750-d42fc7f875d2.shared-subset.csv"
GT_AS_EST = "gt-pbrreal-rgb-mmodel_lmo-test_lmo.shared-subset.csv"
REFERENCES = {
    "megapose": (MEGAPOSE, "reference_errors_megapose_lmo.shared-subset.csv"),
    "gt": (GT_AS_EST, "reference_errors_gt_lmo.shared-subset.csv"),
}
METRICS_MM = ("add_mm", "adi_mm", "ad_mm", "mssd_mm", "te_mm")
METRICS_OTHER = ("mspd_px", "re_deg", "proj_px")


def tolerance(ref: float) -> float:
    return 1e-6 * abs(ref) + 1e-5


@pytest.fixture(scope="module")
def lmo(shared_data: Path):
    base = shared_data / "lmo_bop_subset"
    info = load_models_info(base / "models_eval" / "models_info.json")
    models = {}
    for obj_id, inf in info.items():
        mesh = trimesh.load(base / "models_eval" / f"obj_{obj_id:06d}.ply", process=False)
        models[obj_id] = rc.Model(
            pts=np.asarray(mesh.vertices, np.float64) / 1000.0,
            diameter=inf["diameter"] / 1000.0,
            syms=symmetry_transformations(inf, max_sym_disc_step=0.01),
            faces=np.asarray(mesh.faces, np.int64),
        )
    scene = rc.load_bop_scene(base / "test" / "000002")
    return {
        "base": base,
        "vectors": shared_data / "bop_toolkit_vectors",
        "info": info,
        "models": models,
        "scenes": {2: scene},
        "targets": rc.load_targets(base / "test_targets_bop19.json"),
    }


def read_rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("which", sorted(REFERENCES))
def test_every_per_estimate_error_matches_bop_toolkit(lmo, which):
    est_file, ref_file = REFERENCES[which]
    ests = bop_csv.read_bop_csv(lmo["vectors"] / est_file)
    refs = read_rows(lmo["vectors"] / ref_file)
    assert len(ests) == len(refs) and len(refs) > 300
    scene = lmo["scenes"][2]
    worst = {m: 0.0 for m in METRICS_MM + METRICS_OTHER}
    failures = []
    for est, ref in zip(ests, refs):
        assert (est.im_id, est.obj_id, est.score) == (
            int(ref["im_id"]),
            int(ref["obj_id"]),
            float(ref["score"]),
        )
        (g,) = [g for g in scene.gt[est.im_id] if g.obj_id == est.obj_id]  # LM-O: one instance per object
        m = lmo["models"][est.obj_id]
        K = scene.K[est.im_id]
        symmetric = has_symmetries(lmo["info"][est.obj_id])
        assert symmetric == bool(int(ref["symmetric"]))
        got = {
            "add_mm": pe.add(est.R, est.t, g.R, g.t, m.pts) * 1000,
            "adi_mm": pe.adi(est.R, est.t, g.R, g.t, m.pts) * 1000,
            "mssd_mm": pe.mssd(est.R, est.t, g.R, g.t, m.pts, m.syms) * 1000,
            "te_mm": pe.te(est.t, g.t) * 1000,
            "mspd_px": pe.mspd(est.R, est.t, g.R, g.t, K, m.pts, m.syms),
            "re_deg": pe.re(est.R, g.R),
            "proj_px": pe.proj(est.R, est.t, g.R, g.t, K, m.pts),
        }
        got["ad_mm"] = pe.ad(est.R, est.t, g.R, g.t, m.pts, symmetric) * 1000
        for k, v in got.items():
            r = float(ref[k])
            worst[k] = max(worst[k], abs(v - r))
            if not abs(v - r) <= tolerance(r):
                failures.append((ref["row"], k, v, r))
    print(f"\n{which}: max |Δ| per metric against bop_toolkit:", {k: f"{v:.2e}" for k, v in worst.items()})
    assert not failures, failures[:10]


def test_the_gt_csv_reads_back_as_scene_gt_in_metres(lmo):
    ests = bop_csv.read_bop_csv(lmo["vectors"] / GT_AS_EST)
    raw = json.loads((lmo["base"] / "test" / "000002" / "scene_gt.json").read_text())
    for e in ests:
        (g,) = [g for g in raw[str(e.im_id)] if g["obj_id"] == e.obj_id]
        np.testing.assert_array_equal(e.R, np.reshape(g["cam_R_m2c"], (3, 3)))
        np.testing.assert_allclose(e.t, np.asarray(g["cam_t_m2c"]) / 1000.0, rtol=1e-15)


def test_average_recall_of_the_gt_is_one(lmo):
    ests = bop_csv.read_bop_csv(lmo["vectors"] / GT_AS_EST)
    ar = rc.average_recall(ests, lmo["targets"], lmo["scenes"], lmo["models"])
    assert ar["ar_mssd"] == 1.0 and ar["ar_mspd"] == 1.0


def test_average_recall_of_megapose_equals_the_top1_count_of_the_reference_errors(lmo):
    """LM-O has one instance per object and BOP'19 uses n_top = inst_count = 1, so the recall at θ is the
    fraction of the 354 targets whose best-scoring estimate has (by bop_toolkit's numbers) error < θ."""
    ests = bop_csv.read_bop_csv(lmo["vectors"] / MEGAPOSE)
    ar = rc.average_recall(ests, lmo["targets"], lmo["scenes"], lmo["models"])
    best: dict[tuple[int, int], dict] = {}
    for row in read_rows(lmo["vectors"] / REFERENCES["megapose"][1]):
        key = (int(row["im_id"]), int(row["obj_id"]))
        if key not in best or float(row["score"]) > float(best[key]["score"]):
            best[key] = row
    keys = [(t["im_id"], t["obj_id"]) for t in lmo["targets"]]
    assert len(keys) == 354

    def recall(th, err):
        return sum(1 for k in keys if k in best and err(best[k]) < th) / len(keys)

    ar_mssd = np.mean(
        [
            recall(th, lambda r: float(r["mssd_mm"]) / float(r["diameter_mm"]))
            for th in np.arange(0.05, 0.51, 0.05)
        ]
    )
    ar_mspd = np.mean([recall(th, lambda r: float(r["mspd_px"])) for th in np.arange(5, 51, 5)])
    print(f"\nMegaPose on the 50-image LM-O subset: AR_MSSD {ar['ar_mssd']:.6f}, AR_MSPD {ar['ar_mspd']:.6f}")
    assert ar["ar_mssd"] == pytest.approx(ar_mssd, abs=1e-12)
    assert ar["ar_mspd"] == pytest.approx(ar_mspd, abs=1e-12)
    assert 0.3 < ar["ar_mssd"] < 0.7  # a real method: neither all hits nor all misses


def test_vsd_recall_of_the_gt_in_a_synthetic_depth_image_is_one(lmo):
    """VSD needs depth, which this LM-O copy lacks: the test depth is rendered from the GT of two images (all
    eight objects, nearest surface wins), so the GT poses must get AR_VSD = 1 and a shifted copy less."""
    scene = lmo["scenes"][2]
    im_ids = [3, 8]
    targets = [t for t in lmo["targets"] if t["im_id"] in im_ids]
    depth = {}
    for im in im_ids:
        d = np.full((480, 640), np.inf)
        for g in scene.gt[im]:
            m = lmo["models"][g.obj_id]
            r = pe.render_depth(m.pts, m.faces, scene.K[im], g.R, g.t, 640, 480)
            d = np.where((r > 0) & (r < d), r, d)
        depth[im] = np.where(np.isfinite(d), d, 0.0)
    gt_ests = [
        bop_csv.BopEstimate(2, im, g.obj_id, 1.0, g.R, g.t)
        for im in im_ids
        for g in scene.gt[im]
        if g.obj_id in lmo["models"]
    ]
    ar = rc.average_recall(gt_ests, targets, lmo["scenes"], lmo["models"], depth_loader=lambda s, i: depth[i])
    assert ar["ar_vsd"] == 1.0 and ar["ar"] == 1.0
    shifted = [
        bop_csv.BopEstimate(e.scene_id, e.im_id, e.obj_id, 1.0, e.R, e.t + [0.0, 0.0, 0.01]) for e in gt_ests
    ]
    ar2 = rc.average_recall(
        shifted, targets, lmo["scenes"], lmo["models"], depth_loader=lambda s, i: depth[i]
    )
    assert 0.0 < ar2["ar_vsd"] < 1.0


def test_fast_silhouettes_of_the_lmo_models_equal_the_plain_union(lmo):
    scene = lmo["scenes"][2]
    for g in scene.gt[3]:
        m = lmo["models"][g.obj_id]
        fast = pe.silhouette_polygon(m.pts, m.faces, scene.K[3], g.R, g.t, method="arrangement")
        plain = pe.silhouette_polygon(m.pts, m.faces, scene.K[3], g.R, g.t, method="union")
        assert plain.area > 100, g.obj_id
        assert fast.symmetric_difference(plain).area <= 1e-9 * plain.area, g.obj_id


def test_visib_gt_min_drops_barely_visible_gt_from_the_targets(lmo):
    ests = bop_csv.read_bop_csv(lmo["vectors"] / GT_AS_EST)
    scene = lmo["scenes"][2]
    targets = lmo["targets"]
    target_keys = {(t["im_id"], t["obj_id"]) for t in targets}
    expected = sum(
        1
        for im, gts in scene.gt.items()
        for g in gts
        if (im, g.obj_id) in target_keys and g.visib_fract >= 0.1
    )
    valid = rc.gt_valid_masks(targets, lmo["scenes"], visib_gt_min=0.1)
    errs = rc.calc_errors("mssd", ests, targets, lmo["scenes"], lmo["models"], n_top=-1)
    res = rc.localization_recall(errs, 0.05, targets, lmo["scenes"], valid, n_top=-1, normalize=None)
    assert res["targets_count"] == expected < len(targets) and res["recall"] == 1.0
