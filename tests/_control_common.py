"""Shared inputs of the Control-flow tests: a non-convex test object with large planar faces, keypoints sampled on
its surface, and a small-image randomization config."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from keyloc.control.randomize import RandomizationConfig


def two_box_mesh() -> trimesh.Trimesh:
    """Two boxes side by side with a gap (metres): one part can hide the other, and faces are large planes, so
    inverse depth is exactly bilinear between neighbouring pixel centres on one face."""
    a = trimesh.creation.box(extents=(0.06, 0.05, 0.04))
    b = trimesh.creation.box(extents=(0.03, 0.08, 0.07))
    b.apply_translation((0.06, 0.01, 0.005))
    m = trimesh.util.concatenate([a, b])
    m.apply_translation((0.013, -0.004, 0.02))  # not centred: the dataset must keep this frame
    colors = np.tile([180, 120, 60, 255], (len(m.vertices), 1)).astype(np.uint8)
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=colors)
    return m


def write_object(tmp: Path, n_kp: int = 24, seed: int = 3) -> tuple[Path, Path, np.ndarray]:
    """The test mesh as PLY (metres) and a keypoint-set file of n_kp surface points. Returns paths and xyz."""
    from keyloc.mesh import load_mesh

    tmp.mkdir(parents=True, exist_ok=True)
    mesh = two_box_mesh()
    mesh_path = tmp / "two_boxes.ply"
    mesh.export(mesh_path)
    lm = load_mesh(mesh_path, "m")
    pts, _ = trimesh.sample.sample_surface(lm.mesh, n_kp, seed=seed)
    kp_path = write_keypoints(tmp / "kp.json", lm, pts, seed)
    return mesh_path, kp_path, np.asarray(pts, dtype=np.float64)


def write_keypoints(path: Path, lm, pts: np.ndarray, seed: int = 0) -> Path:
    """A keypoint-set file (keyloc.keypoints v1, canonical hash) of points on a LoadedMesh."""
    from keyloc.keypoints import canonical_sha256

    names = [f"kp{i:02d}" for i in range(len(pts))]
    kp = {
        "format": "keyloc.keypoints",
        "version": 1,
        "units": "m",
        "mesh": {"path": str(lm.path), "sha256": lm.sha256, "scale_to_m": lm.scale_to_m},
        "frame": "mesh",
        "keypoints": [
            {
                "name": n,
                "xyz": [float(x) for x in p],
                "normal": [0.0, 0.0, 1.0],
                "source": "random",
                "link": None,
            }
            for n, p in zip(names, pts)
        ],
        "seeder": {"method": "random", "seed": seed, "n": len(pts)},
        "sha256": canonical_sha256(names, np.asarray(pts)),
    }
    path.write_text(json.dumps(kp))
    return path


def small_config(**kw) -> RandomizationConfig:
    """320x240 (half of LM-O's camera), distractors and sometimes an occluder."""
    base = dict(
        width=320,
        height=240,
        fx=286.2,
        fy=286.8,
        cx=159.6,
        cy=119.5,
        distance_range_m=(0.35, 0.6),
        occluder_probability=0.5,
        n_distractors_range=(0, 2),
        max_truncation=0.2,
    )
    base.update(kw)
    return RandomizationConfig(**base)
