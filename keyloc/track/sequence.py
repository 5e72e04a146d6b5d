"""Rendered test sequences for tracking: a smooth object trajectory with occluders passing in front, optional
motion blur, written as one BOP scene in time order (frame i = image i, 1/fps apart).

The look of the scene (camera, lights, background) is frame 0 of keyloc.control.randomize.sample_frame with no
extras; the object's pose at time τ (s) is, with τ' = max(0, τ − static_s) (the object holds still first):

    R(τ) = R₀·Rz(θ(τ'))·Rx(φ sin(2π f_tilt τ'))           (θ = yaw_rate·τ', about the model's up axis)
    c(τ) = c₀ + (1 − cos(2π f τ'))/2 · (A_x, A_y, A_z)      (f = f_x, f_y, f_z per axis: C¹ at τ' = 0)
    t(τ) = c(τ) − R(τ)·c_model

Occluders (`OccluderEvent`): a box at `depth_fraction` of the object's distance moving along the camera's x
axis across the object's line of sight at constant speed. kind "full": a panel 8 apparent object radii wide
and tall that covers the object's bounding sphere for `full_frames` frames (its silhouette, smaller than the
sphere, a little longer: 12 frames for full_frames = 10 in the demo sequence) (it moves 0.6 apparent radii a frame, so it
enters and leaves in about 3 frames); kind "partial": a pole half an apparent radius wide crossing in
`frames` frames. Motion blur: `blur_samples` > 1 averages that many renders at times spread over `shutter`
of a frame period about the frame's time; the ground truth is the pose at the frame's time.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from keyloc.control.randomize import (
    ExtraObjectParams,
    FrameParams,
    RandomizationConfig,
    for_mesh,
    sample_frame,
)
from keyloc.geometry import rot_x, rot_z

SEQUENCE_FORMAT = "keyloc.sequence"


@dataclass(frozen=True)
class OccluderEvent:
    """An occluder crossing: kind "full" or "partial"; start: the first frame it is meant to touch the object
    (full: the first fully hidden frame is about 3 frames later); full_frames: frames fully hidden (full);
    frames: the crossing's length (partial); depth_fraction: its distance over the object's; direction ±1."""

    kind: str
    start: int
    full_frames: int = 10
    frames: int = 30
    depth_fraction: float = 0.6
    direction: int = 1
    color: tuple[float, float, float] = (0.35, 0.3, 0.25)

    def __post_init__(self) -> None:
        if self.kind not in ("full", "partial"):
            raise ValueError(f"OccluderEvent.kind must be 'full' or 'partial', got {self.kind!r}")
        if self.start < 0 or self.full_frames < 1 or self.frames < 2:
            raise ValueError(
                "OccluderEvent: start >= 0, full_frames >= 1 and frames >= 2 frames are required"
            )
        if not 0.1 <= self.depth_fraction <= 0.9:
            raise ValueError(
                f"OccluderEvent.depth_fraction must lie in [0.1, 0.9], got {self.depth_fraction}"
            )
        if self.direction not in (1, -1):
            raise ValueError(f"OccluderEvent.direction must be 1 or -1, got {self.direction}")


@dataclass(frozen=True)
class SequenceConfig:
    """A sequence (module doc). distance_m: camera to object centre; static_s: seconds before the motion starts;
    yaw_rate (rad/s), tilt_deg, tilt_hz; amplitude_m (x, y, z) and motion_hz (per axis); blur_samples (1: no
    blur) over shutter (fraction of a frame period); noise_sigma: Gaussian sensor noise (8-bit levels, drawn anew
    each frame, so a still object's frames differ as a camera's do); look_seed: the seed of the lights, background
    and noise."""

    n_frames: int = 300
    fps: float = 30.0
    distance_m: float = 0.32
    static_s: float = 2.0
    yaw_rate: float = 0.6
    tilt_deg: float = 12.0
    tilt_hz: float = 0.15
    amplitude_m: tuple[float, float, float] = (0.06, 0.03, 0.04)
    motion_hz: tuple[float, float, float] = (0.12, 0.2, 0.09)
    occluders: tuple[OccluderEvent, ...] = ()
    blur_samples: int = 1
    shutter: float = 0.5
    noise_sigma: float = 2.0
    look_seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.n_frames, int) and self.n_frames >= 1):
            raise ValueError(f"SequenceConfig.n_frames must be an integer >= 1, got {self.n_frames!r}")
        if not self.fps > 0:
            raise ValueError(f"SequenceConfig.fps must be > 0, got {self.fps!r}")
        if not self.distance_m > 0:
            raise ValueError(f"SequenceConfig.distance_m must be > 0 m, got {self.distance_m!r}")
        if not (isinstance(self.blur_samples, int) and self.blur_samples >= 1):
            raise ValueError(
                f"SequenceConfig.blur_samples must be an integer >= 1, got {self.blur_samples!r}"
            )
        if not (np.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise ValueError(f"SequenceConfig.noise_sigma must be >= 0, got {self.noise_sigma!r}")
        if not 0.0 <= self.shutter <= 1.0:
            raise ValueError(f"SequenceConfig.shutter must lie in [0, 1], got {self.shutter!r}")
        if len(self.amplitude_m) != 3 or len(self.motion_hz) != 3:
            raise ValueError("SequenceConfig.amplitude_m and motion_hz need 3 values (x, y, z)")

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> SequenceConfig:
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"SequenceConfig: unknown field(s) {unknown}")
        d["occluders"] = tuple(OccluderEvent(**{**o, "color": tuple(o.get("color", (0.35, 0.3, 0.25)))})
                               for o in d.get("occluders", ()))  # fmt: skip
        for k in ("amplitude_m", "motion_hz"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


def demo_sequence(n_frames: int = 300, fps: float = 30.0, blur_samples: int = 1) -> SequenceConfig:
    """The sequence of issue 30's measurements: 2 s still, then moving; a pole crossing at 4-5 s and a panel
    hiding the object fully from about frame 203 (10 frames over its bounding sphere, 12 over its silhouette,
    at 30 fps), frames scaled to n_frames."""
    s = n_frames / 300.0
    return SequenceConfig(
        n_frames=n_frames,
        fps=fps,
        static_s=2.0 * s * 30.0 / fps,
        occluders=(
            OccluderEvent("partial", start=round(120 * s), frames=max(2, round(36 * s))),
            OccluderEvent("full", start=round(200 * s), full_frames=10, direction=-1),
        ),
        blur_samples=blur_samples,
    )


# ---------------------------------------------------------------------------------------------- trajectory


def object_pose(config: SequenceConfig, R0: np.ndarray, c0: np.ndarray, c_model: np.ndarray, tau: float):
    """(R, t) at time tau (module doc)."""
    tp = max(0.0, tau - config.static_s)
    R = (
        R0
        @ rot_z(config.yaw_rate * tp)
        @ rot_x(math.radians(config.tilt_deg) * math.sin(2 * math.pi * config.tilt_hz * tp))
    )
    w = np.array([(1.0 - math.cos(2 * math.pi * f * tp)) / 2.0 for f in config.motion_hz])
    c = c0 + w * np.asarray(config.amplitude_m, np.float64)
    return R, c - R @ c_model


def occluder_at(
    ev: OccluderEvent, frame: float, c_cam: np.ndarray, radius: float
) -> ExtraObjectParams | None:
    """The event's occluder at (fractional) frame, or None when it is away from the object; c_cam: the object's
    centre (camera frame), radius: its bounding radius."""
    r_app = radius * ev.depth_fraction  # the object's apparent radius at the occluder's depth (m)
    centre = c_cam * ev.depth_fraction  # on the line of sight
    if ev.kind == "full":
        half = 4.0 * r_app
        speed = 2.0 * (half - r_app) / ev.full_frames  # full cover lasts 2 (half − r_app) / speed frames
        # touching at `start`: offset = −(half + r_app) there
        offset = -(half + r_app) + speed * (frame - ev.start)
        size = [2 * half, 2 * half, 0.2 * r_app]
    else:
        half = 0.25 * r_app
        speed = 2.0 * (half + r_app) / ev.frames
        offset = -(half + r_app) + speed * (frame - ev.start)
        size = [2 * half, 6 * r_app, 2 * half]
    if abs(offset) > half + 2.0 * r_app:
        return None
    pos = centre + np.array([ev.direction * offset, 0.0, 0.0])
    return ExtraObjectParams(
        role="occluder", kind="box", R=np.eye(3).tolist(), t=pos.tolist(), size_m=size, color=list(ev.color),
        texture_seed=17 + ev.start,
    )  # fmt: skip


def frame_params(
    config: SequenceConfig,
    base: FrameParams,
    index: int,
    radius: float,
    c_model: np.ndarray,
    sub: float = 0.0,
) -> FrameParams:
    """The FrameParams of frame `index` (+ `sub` of a frame period, for motion blur)."""
    R0, t0 = base.pose()
    c0 = R0 @ c_model + t0
    f = index + sub
    R, t = object_pose(config, R0, c0, c_model, f / config.fps)
    c_cam = R @ c_model + t
    extras = [e for ev in config.occluders if (e := occluder_at(ev, f, c_cam, radius)) is not None]
    return dataclasses.replace(
        base, index=index, R=R.tolist(), t=t.tolist(), prior_R=R.tolist(), prior_t=t.tolist(), extras=extras,
        center_uv=(base.K_array() @ c_cam / c_cam[2])[:2].tolist(), distance_m=float(np.linalg.norm(c_cam)),
        rotation={"mode": "sequence", "time_s": f / config.fps},
    )  # fmt: skip


def base_frame(config: SequenceConfig, randomization: RandomizationConfig, mesh) -> FrameParams:
    """Frame 0's look (camera, lights, background, starting pose) with no extras, the object at distance_m."""
    cfg = for_mesh(
        dataclasses.replace(
            randomization, occluder_probability=0.0, n_distractors_range=(0, 0),
            distance_range_m=(config.distance_m, config.distance_m), max_truncation=0.0,
        ),
        mesh,
    )  # fmt: skip
    return sample_frame(cfg, config.look_seed, 0)


# ---------------------------------------------------------------------------------------------- rendering


def render_sequence(
    mesh_path: str | Path,
    keypoints_path: str | Path,
    out: str | Path,
    config: SequenceConfig,
    randomization: RandomizationConfig | None = None,
    *,
    units: str = "auto",
    obj_id: int = 1,
    progress: bool = False,
) -> dict:
    """Render the sequence into `out` (a new or empty folder) as BOP split "test", scene 0, plus
    sequence.json (the config and fps). Returns {"out", "n_frames", "seconds", "visib_fract": [...]}."""
    import time

    from keyloc.control.generate import (
        GenerateError,
        _camera,
        _dataset_identity,
        _load_inputs,
        _manifest,
        check_out_folder,
        set_thread_env,
    )
    from keyloc.control.groundtruth import render_frame
    from keyloc.formats.bop_writer import FRAMES_PER_SCENE, DatasetWriter
    from keyloc.render.renderer import Renderer

    set_thread_env()
    if config.n_frames > FRAMES_PER_SCENE:
        raise GenerateError(f"a sequence is one BOP scene: n_frames <= {FRAMES_PER_SCENE}")
    out = Path(out)
    check_out_folder(out)
    if out.exists() and any(out.iterdir()):
        raise GenerateError(f"{out}: not empty; a sequence is written into a new or empty folder")
    lm, kp_json, kp_xyz = _load_inputs(mesh_path, keypoints_path, units, False)
    rcfg = for_mesh(randomization or RandomizationConfig(), lm.mesh)
    base = base_frame(config, rcfg, lm.mesh)
    c_model = np.asarray(rcfg.object_center_m, np.float64)
    radius = float(rcfg.object_radius_m)
    identity = _dataset_identity(config.look_seed, rcfg, lm, kp_json, "test", obj_id, False)
    identity["sequence"] = config.to_json()
    manifest = _manifest(mesh_path, lm, identity, config.n_frames, config.look_seed, "test", obj_id)
    writer = DatasetWriter(out, "test")
    writer.write_static({obj_id: lm}, {obj_id: kp_json}, manifest, _camera(rcfg))
    (out / "sequence.json").write_text(
        json.dumps({"format": SEQUENCE_FORMAT, "fps": config.fps, "config": config.to_json()}, indent=1)
        + "\n"
    )
    t0 = time.monotonic()
    visib: list[float] = []
    subs = (
        [0.0]
        if config.blur_samples == 1
        else list(np.linspace(-0.5, 0.5, config.blur_samples) * config.shutter)
    )
    with Renderer(base.width, base.height) as renderer:
        for i in range(config.n_frames):
            params = frame_params(config, base, i, radius, c_model)
            gt = render_frame(renderer, params, lm.mesh, kp_xyz, obj_id=obj_id)
            if len(subs) > 1:
                acc = np.zeros(gt.rgb.shape, np.float64)
                for s in subs:
                    p = frame_params(config, base, i, radius, c_model, sub=float(s))
                    acc += render_frame(renderer, p, lm.mesh, kp_xyz, obj_id=obj_id).rgb
                gt = dataclasses.replace(gt, rgb=np.clip(np.rint(acc / len(subs)), 0, 255).astype(np.uint8))
            if config.noise_sigma > 0:
                rng = np.random.default_rng([config.look_seed, i, 7])
                noisy = gt.rgb + rng.normal(0.0, config.noise_sigma, gt.rgb.shape)
                gt = dataclasses.replace(gt, rgb=np.clip(np.rint(noisy), 0, 255).astype(np.uint8))
            writer.write_frame(i, gt, params.to_json())
            visib.append(float(gt.instances[0].visib_fract))
            if progress and (i + 1) % 50 == 0:
                print(f"sequence: {i + 1}/{config.n_frames} frames", flush=True)
    writer.rebuild_scene(0)
    return {
        "out": str(out),
        "n_frames": config.n_frames,
        "seconds": time.monotonic() - t0,
        "visib_fract": visib,
    }


def read_sequence_fps(root: str | Path, default: float = 30.0) -> float:
    """The fps of a rendered sequence folder (sequence.json), else `default`."""
    p = Path(root) / "sequence.json"
    if not p.exists():
        return default
    return float(json.loads(p.read_text()).get("fps", default))


__all__ = [
    "OccluderEvent",
    "SequenceConfig",
    "demo_sequence",
    "frame_params",
    "object_pose",
    "occluder_at",
    "read_sequence_fps",
    "render_sequence",
]
