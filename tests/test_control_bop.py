"""Reading real BOP data (LM-O subset in shared/data) and writing BOP models that BOP tools can read."""

from __future__ import annotations

import numpy as np
import pytest

from keyloc.formats.bop_reader import (
    Dataset,
    bbox_of_points,
    load_semantic_keypoints,
    render_visibility,
)
from keyloc.pixels import Vis


@pytest.fixture(scope="module")
def lmo(shared_data):
    root = shared_data / "lmo_bop_subset"
    if not root.exists():
        pytest.skip("lmo_bop_subset absent")
    return Dataset(root, split="test")


@pytest.fixture(scope="module")
def lmo_meshes(lmo):
    from keyloc.mesh import load_mesh

    return {obj_id: load_mesh(lmo.model_path(obj_id), "mm").mesh for obj_id in lmo.obj_ids()}


def test_lmo_projected_model_box_matches_bbox_obj(lmo, lmo_meshes):
    assert len(lmo) == 50 and not lmo.is_keyloc
    n = 0
    for f in lmo:
        assert f.depth_path is None
        for inst in f.instances:
            if inst.bbox_obj == [-1, -1, -1, -1]:
                continue
            X = np.asarray(lmo_meshes[inst.obj_id].vertices) @ inst.R.T + inst.t
            uv = (X @ f.K.T)[:, :2] / X[:, 2:3]
            assert np.abs(np.asarray(bbox_of_points(uv)) - inst.bbox_obj).max() <= 2.5, (f.key, inst.obj_id)
            n += 1
    assert n == 375


def test_lmo_visibility_is_unknown_unless_renders_decide(lmo, lmo_meshes, shared_data):
    from keyloc.render.renderer import Renderer

    kps = load_semantic_keypoints(shared_data / "lmo_bop_subset" / "kpts3d_semantic_keypoints.json")
    kps = {k: v for k, v in kps.items() if k in lmo_meshes}
    codes = []
    with Renderer(640, 480) as r:
        for s, i in lmo.frames()[:6]:
            f = lmo.frame(s, i)
            out = render_visibility(f, lmo_meshes, kps, r)
            assert set(out) == {inst.gt_id for inst in f.instances}
            for gt_id, (_uv, z, vis) in out.items():
                assert Vis.VISIBLE not in vis  # the benchvise is not annotated: never sure a point is seen
                codes += vis.tolist()
                inst = f.instances[gt_id]
                X = kps[inst.obj_id] @ inst.R.T + inst.t
                assert np.allclose(z, X[:, 2])
    codes = np.asarray(codes)
    assert (codes == Vis.UNKNOWN).any() and (codes == 2).any() and (codes == 1).any()


def test_textured_model_ply_carries_texture_file(shared_data, tmp_path):
    import trimesh

    from keyloc.formats.bop_writer import write_model_ply
    from keyloc.mesh import load_mesh

    src = shared_data / "pyrender_models"
    obj = next(iter(sorted(src.rglob("*.obj"))), None)
    if obj is None:
        pytest.skip("no textured OBJ in pyrender_models")
    lm = load_mesh(obj, "m")
    assert lm.textured
    written = write_model_ply(tmp_path / "obj_000001.ply", lm.mesh)
    assert [p.name for p in written] == ["obj_000001.ply", "obj_000001.png"]
    header = (tmp_path / "obj_000001.ply").read_bytes().split(b"end_header")[0].decode()
    assert "comment TextureFile obj_000001.png" in header
    back = trimesh.load(tmp_path / "obj_000001.ply", process=False)
    assert np.abs(np.asarray(back.vertices) - np.asarray(lm.mesh.vertices) * 1000.0).max() < 1e-3
    assert np.abs(np.asarray(back.visual.uv) - np.asarray(lm.mesh.visual.uv)).max() < 1e-6
    img = back.visual.material.image
    assert img is not None and img.size == lm.mesh.visual.material.image.size
