"""Procedural keypoint frames for the NN tests (no renderer needed): a textured kite on a smooth random
background, with a distinctly coloured disc at each of its 4 corners. The corners are the keypoints, drawn with
sub-pixel precision (cv2 fixed-point `shift`), so their true image positions are known exactly."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from nn_server.trainer import Sample

SHAPE = np.array([[1.0, 0.0], [0.0, 0.62], [-0.8, 0.0], [0.0, -1.0]])  # asymmetric kite
COLOURS = [(255, 40, 40), (40, 255, 40), (60, 60, 255), (255, 255, 40)]
SHIFT = 4  # cv2 fixed point: 1/16 px


def synth_frame(rng: np.random.Generator, hw: tuple[int, int] = (64, 64)) -> Sample:
    h, w = hw
    low = rng.uniform(0, 255, size=(4, 4, 3)).astype(np.float32)
    img = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)
    img = (img * 0.5 + rng.integers(0, 60, size=(h, w, 3))).astype(np.uint8)
    c = rng.uniform([0.35 * w, 0.35 * h], [0.65 * w, 0.65 * h])
    r = rng.uniform(0.2, 0.28) * min(h, w)
    th = rng.uniform(-np.pi, np.pi)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    uv = c + (SHAPE * r) @ R.T
    pts = np.round(uv * (1 << SHIFT)).astype(np.int32)
    uv = pts / float(1 << SHIFT)  # the exact drawn positions
    cv2.fillPoly(img, [pts], (200, 200, 200), lineType=cv2.LINE_AA, shift=SHIFT)
    for p, col in zip(pts, COLOURS):
        cv2.circle(
            img, tuple(int(v) for v in p), int(2.5 * (1 << SHIFT)), col, -1, lineType=cv2.LINE_AA, shift=SHIFT
        )
    return Sample(image=img, uv=uv, vis=np.full(4, 3), frame_id=str(rng.integers(1 << 30)))


def synth_frames(n: int, seed: int = 0, hw: tuple[int, int] = (64, 64)) -> list[Sample]:
    rng = np.random.default_rng(seed)
    return [synth_frame(rng, hw) for _ in range(n)]


def write_dataset(root: Path, samples: list[Sample], split: str = "train", f_px: float = 100.0) -> Path:
    """Write samples in the keyloc/BOP layout of docs/formats.md (one scene): rgb, scene_camera, scene_gt,
    scene_gt_info (bbox_visib of the keypoints), scene_kp, and keypoints/obj_000001.json."""
    scene = root / split / "000000"
    (scene / "rgb").mkdir(parents=True, exist_ok=True)
    (root / "keypoints").mkdir(parents=True, exist_ok=True)
    cam, gt, info, kp = {}, {}, {}, {}
    for i, s in enumerate(samples):
        cv2.imwrite(str(scene / "rgb" / f"{i:06d}.png"), cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
        h, w = s.image.shape[:2]
        cam[str(i)] = {"cam_K": [f_px, 0, (w - 1) / 2, 0, f_px, (h - 1) / 2, 0, 0, 1], "depth_scale": 0.1}
        gt[str(i)] = [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1000.0], "obj_id": 1}]
        x0, y0 = np.floor(s.uv.min(0)).astype(int).tolist()
        x1, y1 = np.ceil(s.uv.max(0)).astype(int).tolist()
        info[str(i)] = [
            {
                "bbox_obj": [x0, y0, x1 - x0, y1 - y0],
                "bbox_visib": [x0, y0, x1 - x0, y1 - y0],
                "visib_fract": 1.0,
                "px_count_all": 100,
                "px_count_valid": 100,
                "px_count_visib": 100,
            }
        ]
        kp[str(i)] = [
            {
                "obj_id": 1,
                "gt_id": 0,
                "uv": s.uv.tolist(),
                "z_m": [1.0] * len(s.uv),
                "vis": [int(v) for v in s.vis],
            }
        ]
    for name, obj in (("scene_camera", cam), ("scene_gt", gt), ("scene_gt_info", info), ("scene_kp", kp)):
        (scene / f"{name}.json").write_text(json.dumps(obj))
    kps = [
        {
            "name": f"kp{j:02d}",
            "xyz": [0.01 * j, 0.0, 0.0],
            "normal": [0, 0, 1],
            "source": "manual",
            "link": None,
        }
        for j in range(len(samples[0].uv))
    ]
    (root / "keypoints" / "obj_000001.json").write_text(
        json.dumps(
            {
                "format": "keyloc.keypoints",
                "version": 1,
                "units": "m",
                "frame": "mesh",
                "keypoints": kps,
                "sha256": "synthetic-test-set",
            }
        )
    )
    return root
