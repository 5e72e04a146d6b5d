"""Real LM-O CAD models (BOP .ply, millimetres) rendered at their GT poses match BOP's bbox_obj."""

from __future__ import annotations

import json

import numpy as np
import pytest

from keyloc.mesh import load_mesh
from keyloc.render.renderer import Renderer, SceneObject

IMAGES = ("3", "47", "243", "258", "277", "503", "535", "756", "769", "968")  # spread over the sequence


@pytest.fixture(scope="module")
def lmo(shared_data):
    root = shared_data / "lmo_bop_subset"
    scene = root / "test" / "000002"
    gt = json.loads((scene / "scene_gt.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    cams = json.loads((scene / "scene_camera.json").read_text())
    meshes = {}
    for im in IMAGES:
        for e in gt[im]:
            if e["obj_id"] not in meshes:
                meshes[e["obj_id"]] = load_mesh(root / "models" / f"obj_{e['obj_id']:06d}.ply")
    return gt, info, cams, meshes


def test_lmo_models_are_millimetres(lmo):
    _, _, _, meshes = lmo
    for lm in meshes.values():
        assert lm.units_chosen == "mm" and lm.scale_to_m == 0.001
        assert 0.05 < lm.diameter < 0.3


def test_rendered_mask_box_matches_bbox_obj(lmo):
    gt, info, cams, meshes = lmo
    r = Renderer(640, 480)
    worst, n = 0.0, 0
    try:
        for im in IMAGES:
            K = np.asarray(cams[im]["cam_K"], np.float64).reshape(3, 3)
            for e, inf in zip(gt[im], info[im]):
                x, y, w, h = inf["bbox_obj"]
                # bbox_obj is the unclipped box of the projection; a truncated object's mask is clipped
                if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > 639 or y + h > 479:
                    continue
                R = np.asarray(e["cam_R_m2c"], np.float64).reshape(3, 3)
                t = np.asarray(e["cam_t_m2c"], np.float64) / 1000.0
                depth = r.render_depth([SceneObject(meshes[e["obj_id"]].mesh, R, t)], K)
                ys, xs = np.nonzero(depth > 0)
                box = np.array([xs.min(), ys.min(), xs.max(), ys.max()], np.float64)
                ref = np.array([x, y, x + w, y + h], np.float64)
                worst = max(worst, float(np.abs(box - ref).max()))
                n += 1
    finally:
        r.close()
    assert n >= 60
    assert worst <= 2.5, f"worst bbox corner difference {worst} px over {n} instances"
