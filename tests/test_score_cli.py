"""`keyloc score` on real files: bop_toolkit's own per-estimate errors, the AR they imply, bad input, units,
VSD on a depth dataset, and the round trip of `keyloc evaluate`'s estimates.csv.

The reference numbers come from shared/data/bop_toolkit_vectors (bop_toolkit_lib.pose_error on LM-O's
models_eval, in mm). The expected AR is counted here directly from those reference rows, without keyloc's
recall code: LM-O has one instance per object and inst_count 1, so BOP'19 keeps each target's best-scored
estimate and recall(θ) is the fraction of the 354 targets whose kept estimate has error < θ.
"""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from clients.cli import main as keyloc_main
from keyloc.convert.refine import so3_exp
from keyloc.formats import bop_csv
from keyloc.score import pose_error as pe

REPO = Path(__file__).resolve().parents[1]
MEGAPOSE = "cnos-fastsammegapose_lmo-test_16ab01bd-f020-4194-9750-d42fc7f875d2.shared-subset.csv"
GT_AS_EST = "gt-pbrreal-rgb-mmodel_lmo-test_lmo.shared-subset.csv"
REFERENCES = {
    "megapose": (MEGAPOSE, "reference_errors_megapose_lmo.shared-subset.csv"),
    "gt": (GT_AS_EST, "reference_errors_gt_lmo.shared-subset.csv"),
}
ERRORS = ("add_mm", "adi_mm", "ad_mm", "mssd_mm", "mspd_px", "re_deg", "te_mm", "proj_px")


def keyloc(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "clients.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )


# At RE = 0 the arccos turns a one-ulp difference of the cosine into acos(1 - 2^-52) = 1.2e-6 degrees, so the
# GT-as-estimate rows (RE exactly 0 in bop_toolkit's run) get that much more; everything else must be in 1e-6.
RE_ULP_DEG = float(np.degrees(np.arccos(1.0 - 2.0**-52)))


def tolerance(metric: str, ref: float) -> float:
    return 1e-6 + (RE_ULP_DEG if metric == "re_deg" and ref < 1e-3 else 0.0)


def read_rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def lmo(shared_data: Path) -> dict:
    return {"base": shared_data / "lmo_bop_subset", "vectors": shared_data / "bop_toolkit_vectors"}


@pytest.fixture(scope="module", params=sorted(REFERENCES))
def scored(request, lmo, tmp_path_factory) -> dict:
    """One real `keyloc score` run per reference CSV (MegaPose, GT-as-estimates)."""
    est_file, ref_file = REFERENCES[request.param]
    out = tmp_path_factory.mktemp(f"score_{request.param}")
    res = keyloc(
        "score", "--results", str(lmo["vectors"] / est_file), "--dataset", str(lmo["base"]), "--out", str(out)
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return {
        "which": request.param,
        "stdout": res.stdout,
        "report": json.loads((out / "score.json").read_text()),
        "errors": read_rows(out / "errors.csv"),
        "refs": read_rows(lmo["vectors"] / ref_file),
        "md": (out / "report.md").read_text(),
    }


def direct_counts(refs: list[dict], targets: list[dict], obj_id: int | None = None) -> dict:
    """AR_MSSD, AR_MSPD and ADD(-S) < 0.1 d recall counted from bop_toolkit's per-estimate errors."""
    best: dict[tuple[int, int], dict] = {}
    for r in refs:
        key = (int(r["im_id"]), int(r["obj_id"]))
        if key not in best or float(r["score"]) > float(best[key]["score"]):
            best[key] = r
    keys = [(t["im_id"], t["obj_id"]) for t in targets if obj_id is None or t["obj_id"] == obj_id]

    def recall(ok) -> float:
        return sum(1 for k in keys if k in best and ok(best[k])) / len(keys)

    return {
        "n": len(keys),
        "ar_mssd": float(
            np.mean(
                [
                    recall(lambda r, th=th: float(r["mssd_mm"]) / float(r["diameter_mm"]) < th)
                    for th in np.arange(1, 11) * 0.05
                ]
            )
        ),
        # LM-O images are 640 px wide: the MSPD thresholds need no scaling
        "ar_mspd": float(
            np.mean([recall(lambda r, th=th: float(r["mspd_px"]) < th) for th in range(5, 55, 5)])
        ),
        "ad_0.1d": recall(lambda r: float(r["ad_mm"]) < 0.1 * float(r["diameter_mm"])),
    }


def test_every_per_estimate_error_matches_bop_toolkit_to_1e6(scored):
    rows, refs = scored["errors"], scored["refs"]
    assert len(rows) == len(refs) > 300  # LM-O: one GT instance per object, so one row per estimate
    worst = dict.fromkeys(ERRORS, 0.0)
    failures = []
    for got, ref in zip(rows, refs):
        assert (got["im_id"], got["obj_id"], float(got["score"])) == (
            ref["im_id"],
            ref["obj_id"],
            float(ref["score"]),
        )
        assert (got["symmetric"], float(got["diameter_mm"])) == (ref["symmetric"], float(ref["diameter_mm"]))
        for k in ERRORS:
            d = abs(float(got[k]) - float(ref[k]))
            worst[k] = max(worst[k], d)
            if not d <= tolerance(k, float(ref[k])):
                failures.append((got["line"], k, got[k], ref[k]))
    print(f"\n{scored['which']}: max |Δ| against bop_toolkit:", {k: f"{v:.1e}" for k, v in worst.items()})
    assert not failures, failures[:10]


def test_ar_and_per_object_recall_equal_a_direct_count_of_the_reference_errors(scored, lmo):
    targets = json.loads((lmo["base"] / "test_targets_bop19.json").read_text())
    rep = scored["report"]
    want = direct_counts(scored["refs"], targets)
    assert rep["bop19"]["n_targets"] == want["n"] == 354
    assert rep["bop19"]["ar_mssd"] == pytest.approx(want["ar_mssd"], abs=1e-12)
    assert rep["bop19"]["ar_mspd"] == pytest.approx(want["ar_mspd"], abs=1e-12)
    assert rep["thesis"]["recall"]["ad_0.1d"] == pytest.approx(want["ad_0.1d"], abs=1e-12)
    assert sorted(int(o) for o in rep["per_object"]) == [1, 5, 6, 8, 9, 10, 11, 12]
    for o, r in rep["per_object"].items():
        w = direct_counts(scored["refs"], targets, int(o))
        assert (r["n_targets"], r["ar_mssd"], r["ar_mspd"]) == (w["n"], pytest.approx(w["ar_mssd"], abs=1e-12),
                                                                pytest.approx(w["ar_mspd"], abs=1e-12))  # fmt: skip
        assert r["recall"]["ad_0.1d"] == pytest.approx(w["ad_0.1d"], abs=1e-12)
    if scored["which"] == "gt":
        assert rep["bop19"]["ar_mssd"] == rep["bop19"]["ar_mspd"] == 1.0
    else:
        assert 0.3 < rep["bop19"]["ar_mssd"] < 0.7  # a real method: neither all hits nor all misses
        assert f"AR_MSSD {want['ar_mssd']:.4f}  AR_MSPD {want['ar_mspd']:.4f}" in scored["stdout"]
    assert rep["settings"]["vsd"] is False and "ar_vsd" not in rep["bop19"]  # this LM-O copy has no depth
    assert rep["n_estimates_kept"] == sum(int(r["kept"]) for r in scored["errors"])
    assert "| AR_MSSD | AR_MSPD |" in scored["md"]


# ---------------------------------------------------------------------------------------------- bad input


def run_main(capsys, *args: str) -> tuple[int, str]:
    code = keyloc_main(["score", *args])
    return code, capsys.readouterr().err


def megapose_lines(lmo) -> list[str]:
    return (lmo["vectors"] / MEGAPOSE).read_text().splitlines()


def test_bad_csv_fields_give_one_line_naming_file_line_and_field(lmo, tmp_path, capsys):
    lines = megapose_lines(lmo)
    cases = {
        "missing_column": (["scene_id,im_id,obj_id,score,R,t"] + [x.rsplit(",", 1)[0] for x in lines[1:4]],
                           r"line 1: the header lacks column\(s\) time"),
        "non_numeric_R": ([lines[0], lines[1], lines[2].replace(lines[2].split(",")[4].split()[3], "abc", 1)],
                          "line 3: R number 4 of 9, 'abc', is not a number"),
        "short_R": ([lines[0], lines[1].replace(lines[1].split(",")[4], "1 0 0 0 1 0 0 0")],
                    r"line 2: R must have 9 numbers \(row-major 3x3\), got 8"),
        "six_fields": ([lines[0], lines[1].rsplit(",", 1)[0]], "line 2: expected 7 comma-separated fields"),
        "text_obj_id": ([lines[0], "2,38,duck," + lines[1].split(",", 3)[3]], "line 2: obj_id 'duck' is not an integer"),
        "unknown_object": ([lines[0], lines[1], "2,38,3," + lines[2].split(",", 3)[3]],
                           r"line 3: obj_id 3 has no model in .*models_eval \(no obj_000003.ply"),
        "unknown_image": ([lines[0], "2,4," + lines[1].split(",", 2)[2]], "line 2: im_id 4 is not an image of scene 2"),
        "unknown_scene": ([lines[0], "7,38," + lines[1].split(",", 2)[2]], "line 2: scene_id 7 is not a scene of"),
        "two_times_one_image": ([lines[0], lines[1], lines[2].rsplit(",", 1)[0] + ",1.5"],
                                r"line 3: time 1.5 differs from .* \(line 2\) for the same image"),
    }  # fmt: skip
    for name, (content, message) in cases.items():
        p = tmp_path / f"{name}.csv"
        p.write_text("\n".join(content) + "\n")
        code, err = run_main(
            capsys, "--results", str(p), "--dataset", str(lmo["base"]), "--out", str(tmp_path / name)
        )
        assert code != 0, name
        assert len(err.strip().splitlines()) == 1, (name, err)
        assert err.startswith(f"keyloc score: {p} "), (name, err)
        assert re.search(message, err), (name, err)
        assert not (tmp_path / name).exists(), name


def test_a_real_process_exits_nonzero_with_one_line(lmo, tmp_path):
    p = tmp_path / "bad.csv"
    lines = megapose_lines(lmo)
    p.write_text("\n".join([lines[0], lines[1].replace(lines[1].split(",")[4].split()[0], "x1")]) + "\n")
    res = keyloc("score", "--results", str(p), "--dataset", str(lmo["base"]), "--out", str(tmp_path / "r"))
    assert res.returncode == 1 and res.stdout == ""
    assert res.stderr.strip() == f"keyloc score: {p} line 2: R number 1 of 9, 'x1', is not a number"


def duck_only(lmo, tmp_path) -> tuple[Path, Path, list[str]]:
    """A targets file and a MegaPose CSV for the duck (obj 9) alone: a models folder then needs one model."""
    targets = [
        t for t in json.loads((lmo["base"] / "test_targets_bop19.json").read_text()) if t["obj_id"] == 9
    ]
    tp = tmp_path / "duck_targets.json"
    tp.write_text(json.dumps(targets))
    lines = megapose_lines(lmo)
    duck = [lines[0]] + [x for x in lines[1:] if x.split(",")[2] == "9"]
    return tp, tmp_path / "duck.csv", duck


def test_translations_in_metres_are_an_error_naming_the_csv(lmo, tmp_path, capsys):
    tp, csv_path, duck = duck_only(lmo, tmp_path)
    in_m = [duck[0]]
    for x in duck[1:]:
        f = x.split(",")
        f[5] = " ".join(repr(float(v) / 1000.0) for v in f[5].split())
        in_m.append(",".join(f))
    csv_path.write_text("\n".join(in_m) + "\n")
    code, err = run_main(capsys, "--results", str(csv_path), "--dataset", str(lmo["base"]), "--targets", str(tp),
                         "--out", str(tmp_path / "r"))  # fmt: skip
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert f"{csv_path}: the translations are implausible" in err and re.search(
        r"length is 0\.001\d* x the GT's \(metres\?\)", err
    )
    csv_path.write_text("\n".join(duck) + "\n")  # the same rows in mm score fine
    code, err = run_main(capsys, "--results", str(csv_path), "--dataset", str(lmo["base"]), "--targets", str(tp),
                         "--out", str(tmp_path / "r"))  # fmt: skip
    assert code == 0, err


def write_duck_models(lmo, folder: Path, vertex_scale: float, info_scale: float) -> None:
    folder.mkdir()
    mesh = trimesh.load(lmo["base"] / "models_eval" / "obj_000009.ply", process=False)
    mesh.vertices = np.asarray(mesh.vertices) * vertex_scale
    mesh.export(folder / "obj_000009.ply")
    info = json.loads((lmo["base"] / "models_eval" / "models_info.json").read_text())["9"]
    info = {k: v * info_scale if k.startswith(("diameter", "min_", "size_")) else v for k, v in info.items()}
    (folder / "models_info.json").write_text(json.dumps({"9": info}))


def test_models_in_metres_beside_a_models_info_in_mm_are_an_error_naming_the_model(lmo, tmp_path, capsys):
    tp, csv_path, duck = duck_only(lmo, tmp_path)
    csv_path.write_text("\n".join(duck) + "\n")
    write_duck_models(lmo, tmp_path / "models_m", 0.001, 1.0)
    code, err = run_main(capsys, "--results", str(csv_path), "--dataset", str(lmo["base"]), "--targets", str(tp),
                         "--models", str(tmp_path / "models_m"), "--out", str(tmp_path / "r"))  # fmt: skip
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert f"{tmp_path / 'models_m' / 'obj_000009.ply'}: the vertices span 0.108957 file units" in err
    assert "gives diameter 108.999 mm (ratio 1000" in err


def test_models_and_models_info_both_in_metres_are_an_error_naming_models_info(lmo, tmp_path, capsys):
    tp, csv_path, duck = duck_only(lmo, tmp_path)
    csv_path.write_text("\n".join(duck) + "\n")
    write_duck_models(lmo, tmp_path / "models_all_m", 0.001, 0.001)
    code, err = run_main(capsys, "--results", str(csv_path), "--dataset", str(lmo["base"]), "--targets", str(tp),
                         "--models", str(tmp_path / "models_all_m"), "--out", str(tmp_path / "r"))  # fmt: skip
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert err.startswith(
        f"keyloc score: {tmp_path / 'models_all_m' / 'models_info.json'}: object 9's diameter"
    )
    assert "not both in millimetres" in err


# ---------------------------------------------------------------------------------------------- VSD


def test_vsd_of_the_gt_in_a_depth_dataset_is_one_and_a_shifted_pose_less(lmo, tmp_path):
    """A one-image copy of LM-O's GT with depth rendered from the GT (all eight objects, nearest surface
    wins, uint16 at depth_scale 0.1 as BOP stores it): the GT gets AR_VSD = AR = 1, a 10 mm shift less."""
    src = lmo["base"] / "test" / "000002"
    ims = ["3"]
    ds = tmp_path / "lmo_depth"
    scene = ds / "test" / "000002"
    (scene / "rgb").mkdir(parents=True)
    (scene / "depth").mkdir()
    (ds / "models_eval").symlink_to(lmo["base"] / "models_eval")
    gt = {k: v for k, v in json.loads((src / "scene_gt.json").read_text()).items() if k in ims}
    cam = {
        k: dict(v, depth_scale=0.1)
        for k, v in json.loads((src / "scene_camera.json").read_text()).items()
        if k in ims
    }
    info = {k: v for k, v in json.loads((src / "scene_gt_info.json").read_text()).items() if k in ims}
    for name, d in (("scene_gt.json", gt), ("scene_camera.json", cam), ("scene_gt_info.json", info)):
        (scene / name).write_text(json.dumps(d))
    targets = [
        t for t in json.loads((lmo["base"] / "test_targets_bop19.json").read_text()) if str(t["im_id"]) in ims
    ]
    (ds / "test_targets_bop19.json").write_text(json.dumps(targets))
    models = {}
    for o in {g["obj_id"] for k in ims for g in gt[k]}:
        m = trimesh.load(lmo["base"] / "models_eval" / f"obj_{o:06d}.ply", process=False)
        models[o] = (np.asarray(m.vertices) / 1000.0, np.asarray(m.faces))
    ests = []
    for k in ims:
        (scene / "rgb" / f"{int(k):06d}.png").symlink_to(src / "rgb" / f"{int(k):06d}.png")
        K = np.reshape(cam[k]["cam_K"], (3, 3))
        depth = np.full((480, 640), np.inf)
        for g in gt[k]:
            R, t = np.reshape(g["cam_R_m2c"], (3, 3)), np.asarray(g["cam_t_m2c"]) / 1000.0
            r = pe.render_depth(*models[g["obj_id"]], K, R, t, 640, 480)
            depth = np.where((r > 0) & (r < depth), r, depth)
            ests.append(bop_csv.BopEstimate(2, int(k), g["obj_id"], 1.0, R, t, 0.5))
        depth_units = np.where(np.isfinite(depth), np.round(depth * 1000.0 / 0.1), 0).astype(np.uint16)
        cv2.imwrite(str(scene / "depth" / f"{int(k):06d}.png"), depth_units)
    bop_csv.write_bop_csv(tmp_path / "gt.csv", ests)
    shifted = [
        bop_csv.BopEstimate(e.scene_id, e.im_id, e.obj_id, 1.0, e.R, e.t + [0, 0, 0.01], 0.5) for e in ests
    ]
    bop_csv.write_bop_csv(tmp_path / "shifted.csv", shifted)
    out = {}
    for name in ("gt", "shifted"):
        res = keyloc(
            "score",
            "--results",
            str(tmp_path / f"{name}.csv"),
            "--dataset",
            str(ds),
            "--out",
            str(tmp_path / name),
        )
        assert res.returncode == 0, res.stderr[-2000:]
        out[name] = json.loads((tmp_path / name / "score.json").read_text())
        assert out[name]["settings"]["vsd"] is True
    assert out["gt"]["bop19"]["ar_vsd"] == 1.0 and out["gt"]["bop19"]["ar"] == 1.0
    assert 0.0 < out["shifted"]["bop19"]["ar_vsd"] < 1.0
    rows = read_rows(tmp_path / "gt" / "errors.csv")
    assert rows and all(float(r["vsd_tau_0.05"]) < 0.05 for r in rows)  # depth quantised to 0.1 mm
    # a 10 mm shift fails τ = 0.05 d (5.1 mm for the 102 mm ape) wherever the surfaces overlap
    shifted_rows = read_rows(tmp_path / "shifted" / "errors.csv")
    ape = [r for r in shifted_rows if r["obj_id"] == "1"]
    assert ape and all(float(r["vsd_tau_0.05"]) > 0.5 for r in ape)


# ---------------------------------------------------------------------------------------------- evaluate


def load_with_bop_toolkit_rules(path: Path) -> list[dict]:
    """bop_toolkit's reading of a BOP'19 results file (inout.load_bop_results and eval_bop19_pose's time
    check), written from its documented rules: the header is skipped only on line 1 when the line contains
    it, every other line has exactly 7 comma-separated fields, R reshapes to 3x3 and t to 3x1, and the
    estimates of one image give the same time within 1 ms."""
    header = "scene_id,im_id,obj_id,score,R,t,time"
    out, times = [], {}
    with open(path) as f:
        for line_id, line in enumerate(f, start=1):
            if line_id == 1 and header in line:
                continue
            elems = line.split(",")
            assert len(elems) == 7, f"line {line_id}: {line!r}"
            e = {
                "scene_id": int(elems[0]),
                "im_id": int(elems[1]),
                "obj_id": int(elems[2]),
                "score": float(elems[3]),
                "R": np.array(list(map(float, elems[4].split())), np.float64).reshape((3, 3)),
                "t": np.array(list(map(float, elems[5].split())), np.float64).reshape((3, 1)),
                "time": float(elems[6]),
            }
            key = (e["scene_id"], e["im_id"])
            assert abs(times.setdefault(key, e["time"]) - e["time"]) <= 0.001
            out.append(e)
    return out


def test_evaluate_estimates_csv_round_trips_through_keyloc_score(lmo, tmp_path):
    """keyloc evaluate's writer (evaluate.write_outputs, bop_csv) on LM-O duck targets with perturbed GT
    poses: bop_toolkit's rules read estimates.csv as it is, and `keyloc score` reads it unchanged and gives
    the AR, the ADD(-S) recall and the per-target ADD that evaluate reported."""
    from clients.cmd_evaluate import load_object
    from clients.evaluate_report import write_outputs
    from keyloc.formats.bop_reader import Dataset
    from keyloc.score.evaluate import Run, TargetRecord, aggregate, scenes_from_records
    from keyloc.score.recall import GtInstance

    dataset = Dataset(lmo["base"], "test")
    targets = [
        t for t in json.loads((lmo["base"] / "test_targets_bop19.json").read_text()) if t["obj_id"] == 9
    ]
    kp3d = np.array([[0.02, 0.0, 0.0], [0.0, 0.03, 0.0], [0.0, 0.0, 0.04], [-0.02, -0.01, 0.0]])
    obj = load_object(dataset, 9, None, kp3d)
    rng = np.random.default_rng(7)
    run = Run("duck/perturbed", {"pnp": "epnp_iterative"})
    gt_lists = {}
    for n, tg in enumerate(targets):
        frame = dataset.frame(tg["scene_id"], tg["im_id"])
        inst = next(i for i in frame.instances if i.obj_id == 9)
        gt_lists[frame.key] = [GtInstance(i.obj_id, i.R, i.t, i.visib_fract) for i in frame.instances]
        R = so3_exp(rng.normal(0, 0.08, 3)) @ inst.R  # about 8° of rotation error ...
        t = inst.t + rng.normal(0, 0.006, 3)  # ... and 1 cm of translation error
        success = n != 5  # one target where PnP failed: a miss for both
        uv = pe.project_pts(kp3d, frame.K, inst.R, inst.t)
        run.records.append(
            TargetRecord(
                scene_id=frame.scene_id, im_id=frame.im_id, obj_id=9, gt_id=inst.gt_id, K=frame.K, width=640,
                height=480, R_gt=inst.R, t_gt=inst.t, uv_gt=uv, vis=None, bbox_obj=np.asarray(inst.bbox_obj, float),
                px_count_all=float(inst.px_count_all), uv_pred=uv + 1.0, cov_pred=np.tile(np.eye(2), (4, 1, 1)),
                score=np.full(4, 0.5 + 0.01 * n), used=np.ones(4, bool),
                pose={"success": success, "R": R.tolist() if success else None, "t": t.tolist() if success else None,
                      "inliers": [0, 1, 2, 3], "method": "epnp_iterative"},
                time_s=0.05 + 0.001 * n,
            )
        )  # fmt: skip
    scenes = scenes_from_records(run.records, gt_lists)
    agg = aggregate(run, {9: obj}, targets, scenes)
    metrics = {"dataset": str(lmo["base"]), "split": "test", "n_targets": len(targets), "obj_ids": [9],
               "keypoints": "test", "diameters_m": [obj.model.diameter], "runs": {run.label: agg}}  # fmt: skip
    write_outputs(tmp_path / "eval", metrics, [run])
    csv_path = tmp_path / "eval" / "estimates.csv"
    rows = load_with_bop_toolkit_rules(csv_path)
    assert len(rows) == len(targets) - 1
    tp = tmp_path / "duck_targets.json"
    tp.write_text(json.dumps(targets))
    res = keyloc("score", "--results", str(csv_path), "--dataset", str(lmo["base"]), "--targets", str(tp),
                 "--out", str(tmp_path / "score"))  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    rep = json.loads((tmp_path / "score" / "score.json").read_text())
    bop = agg["aggregate"]["bop19"]
    assert 0.0 < bop["ar_mssd"] < 1.0 and 0.0 < bop["ar_mspd"] < 1.0
    assert rep["bop19"]["ar_mssd"] == pytest.approx(bop["ar_mssd"], abs=1e-12)
    assert rep["bop19"]["ar_mspd"] == pytest.approx(bop["ar_mspd"], abs=1e-12)
    assert rep["thesis"]["recall"]["ad_0.1d"] == pytest.approx(
        agg["aggregate"]["recall"]["ad_0.1d"], abs=1e-12
    )
    per_target = {(m["scene_id"], m["im_id"]): m for m in agg["per_target"] if m["success"]}
    errors = read_rows(tmp_path / "score" / "errors.csv")
    assert len(errors) == len(per_target)
    for r in errors:
        m = per_target[(int(r["scene_id"]), int(r["im_id"]))]
        assert float(r["add_mm"]) / 1000.0 == pytest.approx(m["add_m"], rel=1e-9)
        assert float(r["mssd_mm"]) / 1000.0 == pytest.approx(m["mssd_m"], rel=1e-9)
    assert rep["average_time_per_image_s"] == pytest.approx(np.mean([x["time"] for x in rows]), rel=1e-12)


def test_the_score_command_is_registered_and_documented():
    res = keyloc("score", "--help")
    assert res.returncode == 0 and "--results" in res.stdout and "--targets" in res.stdout
    assert "keyloc score --results CSV --dataset DIR" in (REPO / "docs" / "guide" / "scoring.md").read_text()
