"""Reading training samples from a keyloc dataset and from the real LM-O BOP scene (nn_server/dataset.py)."""

import json

import numpy as np
from nn_synth import synth_frames, write_dataset

from keyloc.keypoints import canonical_sha256
from nn_server.dataset import DatasetSamples, index_dataset


def test_keyloc_dataset_samples_come_back_as_written(tmp_path):
    frames = synth_frames(5, seed=4)
    write_dataset(tmp_path, frames)
    refs, kset, obj_id = index_dataset(tmp_path)
    assert obj_id == 1 and len(refs) == 5 and kset.names == ["kp00", "kp01", "kp02", "kp03"]
    ds = DatasetSamples(refs)
    for s, f in zip(ds, frames):
        assert np.array_equal(s.image, f.image)
        assert np.allclose(s.uv, f.uv) and np.array_equal(s.vis, f.vis)
        # scene_gt_info's integer [x, y, w, h] (w = x_max - x_min, bop_toolkit) back to corners
        assert np.array_equal(s.box, [*np.floor(f.uv.min(0)), *np.ceil(f.uv.max(0))])


def test_real_lmo_keypoints_projected_from_gt_fall_in_the_object_box(shared_data, tmp_path):
    root = shared_data / "lmo_bop_subset"
    sem = json.loads((root / "kpts3d_semantic_keypoints.json").read_text())["lmo"]["1"]
    names = [f"kp{i:02d}" for i in range(len(sem))]
    xyz = np.asarray(sem, np.float64) / 1000.0  # BOP millimetres -> keyloc metres
    sha = canonical_sha256(names, xyz)
    kp_file = tmp_path / "ape.json"
    kp_file.write_text(
        json.dumps(
            {
                "format": "keyloc.keypoints",
                "version": 1,
                "units": "m",
                "frame": "mesh",
                "sha256": sha,
                "keypoints": [
                    {
                        "name": names[i],
                        "xyz": p.tolist(),
                        "normal": [0, 0, 1],
                        "source": "imported",
                        "link": None,
                    }
                    for i, p in enumerate(xyz)
                ],
            }
        )
    )
    refs, kset, obj_id = index_dataset(root, "test", obj_id=1, keypoints=kp_file)
    scene = root / "test" / "000002"
    gt = json.loads((scene / "scene_gt.json").read_text())
    gt_info = json.loads((scene / "scene_gt_info.json").read_text())
    with_ape = [k for k, insts in gt.items() if any(i["obj_id"] == 1 for i in insts)]
    assert len(refs) == len(with_ape) and kset.sha256 == sha
    ds = DatasetSamples(refs[:8])
    for ref, s in zip(refs[:8], ds):
        assert s.image.shape == (480, 640, 3)
        assert set(np.unique(s.vis)) <= {0, 4}  # no depth: visibility is unknown, never "visible"
        _, _, im_id, gt_id = ref.frame_id.split("/")
        x, y, w, h = gt_info[im_id][int(gt_id)]["bbox_obj"]  # box of the projected model
        uv = s.uv[s.vis == 4]
        assert len(uv) > 0
        assert np.all(
            (uv[:, 0] >= x - 3) & (uv[:, 0] <= x + w + 3) & (uv[:, 1] >= y - 3) & (uv[:, 1] <= y + h + 3)
        )
