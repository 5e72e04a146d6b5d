"""Object localisation without a prior: a coarse full-image pass that picks the keypoint network's crop.

At CPU resolutions a full-image keypoint network cannot find a 40 px object in a 640x480 photo (the object is a
few heatmap cells). The localiser is a small hourglass (nn_server.nets.hourglass through nn_server.trainer, in
"full" mode at low resolution) trained on renders to put heatmaps on 9 *box points* of the object: the centre of
its bounding sphere and the 8 corners of its model-frame box (keyloc.convert.crop). At inference:

1. one pass on the downscaled full image gives the 9 points (image px) and their heatmap peaks (scores);
2. RANSAC EPnP (keyloc.convert.pnp) on the points gives a coarse pose; its bounding-sphere box
   (crop.box_from_pose) is the region, when the pose is plausible (in front of the camera, within the trained
   distance range, box centre near the detected centre);
3. otherwise the box is centred on the detected centre with half-size median(‖corner − centre‖) / 0.8
   (projected box corners lie at about 0.8 of the sphere's apparent radius from its centre, averaged over
   views).

The crop then goes to the keypoint network at a fixed scale (the box scales with the object), and that network's
covariances are carried back to the image by nn_server.uncertainty.covariance.to_image_frame (inside
nn_server.uncertainty.predict.predict_keypoints). No ground truth is used at inference.

`train_for` is the budgeted training loop shared by the localiser and the keypoint networks: steps of
Trainer.train_on over batches drawn by a caller's function, until a wall-clock budget or a step count.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from nn_server.heatmaps import HeatmapSpec
from nn_server.nets.common import register_model
from nn_server.nets.hourglass import HourglassConfig, HourglassNet
from nn_server.trainer import InputConfig, Sample, TrainConfig, Trainer


@dataclass(frozen=True)
class LocalizerConfig(HourglassConfig):
    """The hourglass with the trainer's "ce_l1" loss (spatial softmax cross-entropy + soft-argmax L1): with the
    "mse" loss a few hundred CPU steps leave the maps near zero for objects a few cells wide (measured: loss
    0.00147 -> 0.00136 in 285 steps on LM-O duck renders), while the cross-entropy's gradient is on the peak
    location from the first step."""

    name: str = "localizer"
    num_keypoints: int = 9
    l1_weight: float = 0.05


@register_model("localizer", LocalizerConfig)
class LocalizerNet(HourglassNet):
    loss_kind = "ce_l1"


@dataclass(frozen=True)
class HourglassCEConfig(HourglassConfig):
    """A keypoint hourglass trained with the same "ce_l1" loss (for the crops of experiments/lmo.py, beside the
    thesis's mse hourglass). Its maps are logits: the covariance methods that read heatmaps as beliefs
    (moments, moments_paper) do not apply to it."""

    name: str = "hourglass_ce"
    l1_weight: float = 0.05


@register_model("hourglass_ce", HourglassCEConfig)
class HourglassCENet(HourglassNet):
    loss_kind = "ce_l1"


# Sized for a shared 2-core CPU: ~0.2 s per batch of 8 at 144x192 (each heatmap cell is 13 px of a 640 px image).
LOCALIZER_MODEL = {"name": "localizer", "num_keypoints": 9, "features": 32, "depth": 3, "dropout_p": 0.0}
LOCALIZER_INPUT = {"height": 144, "width": 192, "mode": "full"}
LOCALIZER_HEATMAP = {"stride": 4, "sigma_px": 4.0}
CORNER_TO_SPHERE = 0.8  # mean projected corner distance / apparent sphere radius (see module doc)


def localizer_points(centre_m: np.ndarray, corners_m: np.ndarray) -> np.ndarray:
    """[9, 3] model-frame points the localiser finds: the sphere centre, then the 8 box corners."""
    return np.vstack([np.asarray(centre_m, np.float64).reshape(1, 3), np.asarray(corners_m, np.float64)])


def make_localizer(train: dict | None = None, seed: int = 0) -> Trainer:
    """A fresh localiser trainer (full-image input, 9 box points)."""
    tc = {"lr": 2e-3, "batch_size": 8, "warmup_steps": 20, "grad_clip": 10.0, "seed": seed}
    tc.update(train or {})
    return Trainer(
        dict(LOCALIZER_MODEL),
        InputConfig.from_dict(LOCALIZER_INPUT),
        HeatmapSpec.from_dict(LOCALIZER_HEATMAP),
        TrainConfig.from_dict(tc),
        keypoint_names=["centre"] + [f"corner{i}" for i in range(8)],
    )


def train_for(
    trainer: Trainer,
    draw_batch: Callable[[np.random.Generator, int], list[Sample]],
    budget_s: float,
    max_steps: int | None = None,
    seed: int = 0,
    log: Callable[[dict], None] | None = None,
    log_every: int = 25,
) -> dict:
    """Train until budget_s seconds of wall clock (or max_steps) have passed; returns {"steps", "seconds",
    "loss_first", "loss_last", "history": [[step, seconds, loss], ...]}. The budget is checked before each
    step, so a run exceeds it by at most one step."""
    rng = np.random.default_rng(seed)
    bs = trainer.train_cfg.batch_size
    t0 = time.perf_counter()
    hist: list[list[float]] = []
    n = 0
    while True:
        el = time.perf_counter() - t0
        if el >= budget_s or (max_steps is not None and n >= max_steps):
            break
        r = trainer.train_on(draw_batch(rng, bs))
        n += 1
        if n == 1 or n % log_every == 0:
            row = [trainer.step_count, time.perf_counter() - t0, r["loss"]]
            hist.append(row)
            if log is not None:
                log({"step": row[0], "seconds": row[1], "loss": row[2]})
    losses = [h[2] for h in hist]
    return {
        "steps": n,
        "seconds": time.perf_counter() - t0,
        "loss_first": losses[0] if losses else None,
        "loss_last": float(trainer.last_loss) if n else None,
        "history": hist,
    }


@dataclass
class Localization:
    box: np.ndarray  # (x0, y0, x1, y1) image px
    uv: np.ndarray  # [9, 2] image px
    score: np.ndarray  # [9]
    source: str  # "pose" | "centre"
    R: np.ndarray | None = None  # the coarse pose, when source == "pose"
    t: np.ndarray | None = None


def localize(
    trainer: Trainer,
    image: np.ndarray,
    K: np.ndarray,
    points_m: np.ndarray,
    radius_m: float,
    distance_range_m: tuple[float, float] = (0.3, 2.5),
    ransac_px: float = 12.0,
) -> Localization:
    """The crop region of the object in `image` (module doc). points_m: localizer_points (model frame, m);
    radius_m: the bounding sphere's radius; distance_range_m: plausible camera distances of the coarse pose."""
    from keyloc.convert.crop import box_from_centre, box_from_pose
    from keyloc.convert.pnp import solve_pnp

    r = trainer.predict_arrays(image)
    uv, score = r["uv"], r["score"]
    centre = uv[0]
    spread = np.median(np.linalg.norm(uv[1:] - centre, axis=1))
    fallback_radius = max(4.0, float(spread) / CORNER_TO_SPHERE)
    try:
        res = solve_pnp(points_m, uv, K, method="epnp_iterative", ransac=True, ransac_px=ransac_px)
    except Exception:  # a degenerate point set: OpenCV raises; the centre box still works
        res = None
    if res is not None and res.success:
        c = res.R @ points_m[0] + res.t
        box = box_from_pose(K, res.R, res.t, points_m[0], radius_m)
        if box is not None and distance_range_m[0] <= np.linalg.norm(c) <= distance_range_m[1]:
            bc = 0.5 * (box[:2] + box[2:])
            half = 0.5 * (box[2] - box[0])
            if np.linalg.norm(bc - centre) <= max(half, fallback_radius):
                return Localization(box, uv, score, "pose", res.R, res.t)
    return Localization(box_from_centre(centre, fallback_radius), uv, score, "centre")
