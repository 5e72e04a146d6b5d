"""Domain randomization: one config dataclass, one pure sampler per frame.

`sample_frame(config, seed, index)` draws every randomized value of frame `index` from
`np.random.default_rng(np.random.SeedSequence([seed, index]))`, so a frame depends on (seed, index) only,
never on the worker that renders it or on the frames drawn before it. The result, `FrameParams`, is plain
data: `to_json()` gives the record stored in scene_randomization.json and `FrameParams.from_json` reads it
back, so a frame can be re-rendered from its record alone (procedural backgrounds and textures carry their
own integer seed for that reason).

Conventions: OpenCV camera frame, T_cam_model (x_cam = R @ x_model + t), metres, radians inside and degrees
only in config fields whose name ends in `_deg`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from dataclasses import dataclass, field
from typing import Self

import numpy as np

from keyloc.geometry import rot_x, rot_y, rot_z, uniform_rotation  # noqa: F401  (uniform_rotation re-exported)
from keyloc.pixels import intrinsics
from keyloc.plain_json import json_ready

ROTATION_MODES = ("so3", "bounds", "upright")
BACKGROUND_MODES = ("procedural", "photos", "mixed")
PROCEDURAL_KINDS = ("solid", "gradient", "noise", "texture")
LIGHT_KINDS = ("directional", "point", "spot")
PRIMITIVE_KINDS = ("box", "sphere", "cylinder", "capsule")


class JsonFields:
    """What keyloc's JSON dataclasses share: to_json (json_ready of the fields) and the check their from_json
    makes first (no field the dataclass lacks)."""

    def to_json(self) -> dict:
        return json_ready(dataclasses.asdict(self))

    @classmethod
    def check_fields(cls, d: dict) -> None:
        """ValueError "<class>: unknown fields [...]" when d holds a key that is no field of cls."""
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}")


@dataclass
class RandomizationConfig(JsonFields):
    """Every knob of the randomized scene. Defaults give a usable dataset for a ~0.1-0.3 m object.

    Object geometry (`object_center_m`, `object_radius_m`: the model-frame centre and radius of a sphere
    that holds the mesh) is part of the config so that sample_frame needs nothing else; fill it with
    `for_mesh(config, mesh)`.
    """

    # image and base intrinsics (fx, fy, cx, cy in pixels; OpenCV)
    width: int = 640
    height: int = 480
    fx: float = 572.4114
    fy: float = 573.57043
    cx: float = 325.2611
    cy: float = 242.04899
    # intrinsics jitter: f *= 1 + U[-focal_jitter, focal_jitter] (same factor for fx, fy, keeping the aspect),
    # cx, cy += U[-principal_jitter_px, principal_jitter_px] each
    focal_jitter: float = 0.0
    principal_jitter_px: float = 0.0

    # object geometry (model frame, metres); see for_mesh
    object_center_m: tuple[float, float, float] | None = None
    object_radius_m: float | None = None

    # object rotation: "so3" uniform; "bounds" R = Rz(roll) Rx(pitch) Ry(yaw) @ base_rotation, angles uniform
    # in the ranges; "upright" the camera looks at the object from elevation in elevation_range_deg above
    # the plane normal to up_axis (model frame), any azimuth, with roll_range_deg about the optical axis.
    rotation_mode: str = "so3"
    yaw_range_deg: tuple[float, float] = (-180.0, 180.0)
    pitch_range_deg: tuple[float, float] = (-90.0, 90.0)
    roll_range_deg: tuple[float, float] = (-180.0, 180.0)
    base_rotation: tuple[tuple[float, float, float], ...] = (
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.0, 0.0, 1.0),
    )
    up_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    elevation_range_deg: tuple[float, float] = (10.0, 80.0)
    upright_roll_range_deg: tuple[float, float] = (-10.0, 10.0)

    # distance from the camera centre to the object's centre; in metres if given, else in object diameters
    distance_range_m: tuple[float, float] | None = None
    distance_range_diameters: tuple[float, float] = (2.5, 6.0)
    # fraction of the bounding-circle diameter that may fall outside the image (0: fully in view)
    max_truncation: float = 0.0

    # backgrounds: "procedural" needs no files; "photos" needs background_dir; "mixed" picks either with
    # photo_probability
    background_mode: str = "procedural"
    background_dir: str | None = None
    photo_probability: float = 0.7
    procedural_kinds: tuple[str, ...] = PROCEDURAL_KINDS
    # photo scale relative to the smallest scale that covers the image; >1 zooms in before the random crop
    photo_scale_range: tuple[float, float] = (1.0, 2.0)
    photo_flip_probability: float = 0.5

    # lights, in the camera frame
    n_lights_range: tuple[int, int] = (1, 3)
    light_kinds: tuple[str, ...] = LIGHT_KINDS
    # directional lights: the direction they travel makes at most this angle with the optical axis
    light_cone_deg: float = 70.0
    # intensity of a directional light; point and spot lights get intensity * distance^2 so that they light
    # the object about as brightly
    light_intensity_range: tuple[float, float] = (0.7, 2.5)
    light_distance_range_diameters: tuple[float, float] = (2.0, 6.0)
    # colour = (1 - s) * white + s * random rgb, s ~ U[0, light_color_saturation]
    light_color_saturation: float = 0.3
    ambient_range: tuple[float, float] = (0.05, 0.35)

    # distractors: anywhere in view, not intersecting the object's sphere
    n_distractors_range: tuple[int, int] = (0, 3)
    # occluders: between camera and object, covering part of it, so that some keypoints are really occluded
    occluder_probability: float = 0.3
    n_occluders_range: tuple[int, int] = (1, 1)
    # occluder radius relative to the object's apparent radius at the occluder's depth
    occluder_size_range: tuple[float, float] = (0.25, 0.6)
    primitive_kinds: tuple[str, ...] = PRIMITIVE_KINDS
    # other meshes used as distractors/occluders (paths, metres); primitives when empty
    distractor_meshes: tuple[str, ...] = ()
    distractor_mesh_probability: float = 0.5
    distractor_size_range_diameters: tuple[float, float] = (0.3, 1.0)
    # probability that a primitive gets a procedural texture instead of a flat colour
    primitive_texture_probability: float = 0.5

    # prior pose for prior-knowledge models: R_prior = exp(angle * axis) @ R (left, camera frame), axis uniform
    # on the sphere, angle ~ U[0, prior_rot_max_deg]; t_prior = t + d, d uniform in a ball of prior_trans_ball_m
    prior_rot_max_deg: float = 5.0
    prior_trans_ball_m: float = 0.02

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""

        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"RandomizationConfig.{name}: {why}")

        if self.width < 8 or self.height < 8:
            raise bad("width", "image must be at least 8x8")
        for name in ("fx", "fy"):
            if not getattr(self, name) > 0:
                raise bad(name, "must be > 0")
        if self.rotation_mode not in ROTATION_MODES:
            raise bad("rotation_mode", f"must be one of {ROTATION_MODES}")
        if self.background_mode not in BACKGROUND_MODES:
            raise bad("background_mode", f"must be one of {BACKGROUND_MODES}")
        if self.background_mode != "procedural" and not self.background_dir:
            raise bad("background_dir", f"needed for background_mode={self.background_mode!r}")
        for k in self.procedural_kinds:
            if k not in PROCEDURAL_KINDS:
                raise bad("procedural_kinds", f"{k!r} not in {PROCEDURAL_KINDS}")
        if not self.procedural_kinds:
            raise bad("procedural_kinds", "must not be empty")
        for k in self.light_kinds:
            if k not in LIGHT_KINDS:
                raise bad("light_kinds", f"{k!r} not in {LIGHT_KINDS}")
        for k in self.primitive_kinds:
            if k not in PRIMITIVE_KINDS:
                raise bad("primitive_kinds", f"{k!r} not in {PRIMITIVE_KINDS}")
        for name in (
            "yaw_range_deg",
            "pitch_range_deg",
            "roll_range_deg",
            "elevation_range_deg",
            "upright_roll_range_deg",
            "distance_range_diameters",
            "photo_scale_range",
            "n_lights_range",
            "light_intensity_range",
            "light_distance_range_diameters",
            "ambient_range",
            "n_distractors_range",
            "n_occluders_range",
            "occluder_size_range",
            "distractor_size_range_diameters",
        ):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise bad(name, f"lower bound {lo} above upper bound {hi}")
        if self.distance_range_m is not None:
            lo, hi = self.distance_range_m
            if not 0 < lo <= hi:
                raise bad("distance_range_m", "need 0 < lo <= hi")
        if not 0 < self.distance_range_diameters[0]:
            raise bad("distance_range_diameters", "must be > 0")
        if not 0 <= self.max_truncation <= 1:
            raise bad("max_truncation", "must be in [0, 1]")
        if not 0 <= self.focal_jitter < 1:
            raise bad("focal_jitter", "must be in [0, 1)")
        if self.photo_scale_range[0] < 1.0:
            raise bad("photo_scale_range", "must be >= 1 (the photo has to cover the image)")
        if self.n_lights_range[0] < 0 or self.n_distractors_range[0] < 0 or self.n_occluders_range[0] < 0:
            raise bad("n_lights_range", "counts must be >= 0")
        if self.elevation_range_deg[0] < -89.0 or self.elevation_range_deg[1] > 89.0:
            raise bad("elevation_range_deg", "must lie in [-89, 89] (the view direction is undefined at 90)")
        if np.linalg.norm(self.up_axis) == 0:
            raise bad("up_axis", "must be non-zero")
        Rb = np.asarray(self.base_rotation, dtype=np.float64)
        if Rb.shape != (3, 3) or not np.allclose(Rb @ Rb.T, np.eye(3), atol=1e-6) or np.linalg.det(Rb) < 0:
            raise bad("base_rotation", "must be a 3x3 rotation matrix")
        if self.prior_rot_max_deg < 0 or self.prior_trans_ball_m < 0:
            raise bad("prior_rot_max_deg", "prior error bounds must be >= 0")
        for name in (
            "photo_probability",
            "occluder_probability",
            "distractor_mesh_probability",
            "photo_flip_probability",
            "primitive_texture_probability",
        ):
            if not 0 <= getattr(self, name) <= 1:
                raise bad(name, "must be a probability in [0, 1]")

    @classmethod
    def from_json(cls, d: dict) -> RandomizationConfig:
        cls.check_fields(d)
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name not in d:
                continue
            v = d[f.name]
            kw[f.name] = _tupleize(v) if isinstance(v, list) else v
        return cls(**kw)


def _tupleize(v):
    return tuple(_tupleize(x) if isinstance(x, list) else x for x in v)


def for_mesh(config: RandomizationConfig, mesh) -> RandomizationConfig:
    """The config with the object's bounding sphere filled in from a trimesh mesh (metres, model frame).

    The sphere is centred on the axis-aligned box centre, radius = max vertex distance from it.
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    c = 0.5 * (v.min(axis=0) + v.max(axis=0))
    r = float(np.linalg.norm(v - c, axis=1).max())
    return dataclasses.replace(config, object_center_m=tuple(float(x) for x in c), object_radius_m=r)


# ---------------------------------------------------------------------------------------------------------
# frame parameters


@dataclass
class LightParams:
    kind: str
    direction: list[float]  # unit vector, the direction the light travels (camera frame)
    position: list[float]  # metres, camera frame (unused for directional lights)
    color: list[float]  # RGB in [0, 1]
    intensity: float


@dataclass
class BackgroundParams:
    """kind "photo": path (relative to config.background_dir), scale, x0, y0 (crop corner in the scaled
    photo), flip; procedural kinds: seed plus the kind's own parameters in `params`."""

    kind: str
    path: str | None = None
    scale: float = 1.0
    x0: int = 0
    y0: int = 0
    flip: bool = False
    seed: int = 0
    params: dict = field(default_factory=dict)


@dataclass
class ExtraObjectParams:
    """A distractor or occluder: a primitive (kind + size_m + colour or texture) or a mesh (path)."""

    role: str  # "distractor" | "occluder"
    kind: str  # a PRIMITIVE_KINDS entry or "mesh"
    R: list[list[float]]
    t: list[float]
    size_m: list[float]  # box: extents; sphere: [radius]; cylinder/capsule: [radius, height]; mesh: [scale]
    color: list[float]  # RGB in [0, 1]
    texture_seed: int | None = None  # procedural texture for primitives, None = flat colour
    path: str | None = None


class SceneParams(JsonFields):
    """What the parameters of a frame (FrameParams, RobotFrameParams: dataclasses with R, t, prior_R, prior_t,
    lights, background and extras) share: plain JSON both ways, and the poses as arrays."""

    @classmethod
    def from_json(cls, d: dict) -> Self:
        d = dict(d)
        d["lights"] = [LightParams(**x) for x in d["lights"]]
        d["background"] = BackgroundParams(**d["background"])
        d["extras"] = [ExtraObjectParams(**x) for x in d["extras"]]
        return cls(**d)

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.R, dtype=np.float64), np.asarray(self.t, dtype=np.float64)

    def prior_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.prior_R, dtype=np.float64), np.asarray(self.prior_t, dtype=np.float64)


@dataclass
class FrameParams(SceneParams):
    seed: int
    index: int
    width: int
    height: int
    K: list[list[float]]
    R: list[list[float]]  # T_cam_model of the target object
    t: list[float]
    rotation: dict  # how R was drawn (mode and angles), for the record
    distance_m: float
    center_uv: list[float]  # where the object's sphere centre projects
    lights: list[LightParams]
    ambient: list[float]
    background: BackgroundParams
    extras: list[ExtraObjectParams]
    prior_R: list[list[float]]
    prior_t: list[float]
    prior_error: dict  # axis, angle_deg, dt_m

    def K_array(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64)


# ---------------------------------------------------------------------------------------------------------
# rotation helpers (plain functions over numpy arrays)


def axis_angle_to_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: R = I + sin(a) [k]x + (1 - cos(a)) [k]x^2 for a unit axis k."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * Kx + (1.0 - math.cos(angle)) * (Kx @ Kx)


def uniform_unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross of two 3-vectors with the same products and differences, so the same bits, at a tenth of its
    cost (it was half of a pool view's sampling)."""
    a0, a1, a2 = (float(v) for v in a)
    b0, b1, b2 = (float(v) for v in b)
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def look_rotation(forward_model: np.ndarray, up_model: np.ndarray) -> np.ndarray:
    """R (model -> camera) for a camera whose optical axis is `forward_model` and whose image 'up' (-y)
    is as close as possible to `up_model`; both given in the model frame."""
    z = forward_model / np.linalg.norm(forward_model)
    u = up_model / np.linalg.norm(up_model)
    y = -(u - np.dot(u, z) * z)
    y /= np.linalg.norm(y)
    x = _cross3(y, z)
    return np.stack([x, y, z])


# ---------------------------------------------------------------------------------------------------------
# sampling


def frame_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def _u(rng: np.random.Generator, lo_hi) -> float:
    lo, hi = lo_hi
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def _randint(rng: np.random.Generator, lo_hi) -> int:
    lo, hi = lo_hi
    return int(rng.integers(int(lo), int(hi) + 1))


def _sample_K(config: RandomizationConfig, rng: np.random.Generator) -> np.ndarray:
    s = 1.0 + (_u(rng, (-config.focal_jitter, config.focal_jitter)) if config.focal_jitter > 0 else 0.0)
    pj = config.principal_jitter_px
    dcx = _u(rng, (-pj, pj)) if pj > 0 else 0.0
    dcy = _u(rng, (-pj, pj)) if pj > 0 else 0.0
    return intrinsics(config.fx * s, config.fy * s, config.cx + dcx, config.cy + dcy)


def _sample_rotation(config: RandomizationConfig, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    if config.rotation_mode == "so3":
        return uniform_rotation(rng), {"mode": "so3"}
    if config.rotation_mode == "bounds":
        yaw = math.radians(_u(rng, config.yaw_range_deg))
        pitch = math.radians(_u(rng, config.pitch_range_deg))
        roll = math.radians(_u(rng, config.roll_range_deg))
        Rb = np.asarray(config.base_rotation, dtype=np.float64)
        R = rot_z(roll) @ rot_x(pitch) @ rot_y(yaw) @ Rb
        return R, {
            "mode": "bounds",
            "yaw_deg": math.degrees(yaw),
            "pitch_deg": math.degrees(pitch),
            "roll_deg": math.degrees(roll),
        }
    # upright: camera on a sphere around the object, elevation above the plane normal to up_axis
    up = np.asarray(config.up_axis, dtype=np.float64)
    up /= np.linalg.norm(up)
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _cross3(up, helper)
    e1 /= np.linalg.norm(e1)
    e2 = _cross3(up, e1)
    elev = math.radians(_u(rng, config.elevation_range_deg))
    azim = float(rng.uniform(0.0, 2.0 * math.pi))
    roll = math.radians(_u(rng, config.upright_roll_range_deg))
    cam_dir = math.cos(elev) * (math.cos(azim) * e1 + math.sin(azim) * e2) + math.sin(elev) * up
    R = rot_z(roll) @ look_rotation(-cam_dir, up)
    return R, {
        "mode": "upright",
        "elevation_deg": math.degrees(elev),
        "azimuth_deg": math.degrees(azim),
        "roll_deg": math.degrees(roll),
    }


def _sample_center(
    config: RandomizationConfig, rng: np.random.Generator, K: np.ndarray, radius: float
) -> tuple[float, np.ndarray, np.ndarray]:
    """Distance, pixel and camera-frame position of the object's sphere centre, keeping it in view.

    The centre's pixel is uniform over the image shrunk by (1 - 2 * max_truncation) times the sphere's
    apparent radius on each side, so with max_truncation = 0 the whole bounding circle is in view.
    """
    if config.distance_range_m is not None:
        d = _u(rng, config.distance_range_m)
    else:
        d = _u(rng, config.distance_range_diameters) * 2.0 * radius
    f = min(K[0, 0], K[1, 1])
    # apparent radius of a sphere at distance d: asin(r/d) subtends f * tan(asin(r/d)) pixels
    r_px = f * math.tan(math.asin(min(radius / d, 0.999)))
    margin = r_px * (1.0 - 2.0 * config.max_truncation)
    lo_u, hi_u = margin, config.width - 1 - margin
    lo_v, hi_v = margin, config.height - 1 - margin
    u = float(rng.uniform(lo_u, hi_u)) if lo_u < hi_u else 0.5 * (config.width - 1)
    v = float(rng.uniform(lo_v, hi_v)) if lo_v < hi_v else 0.5 * (config.height - 1)
    ray = np.linalg.solve(K, np.array([u, v, 1.0]))
    c_cam = d * ray / np.linalg.norm(ray)
    return d, np.array([u, v]), c_cam


def _sample_lights(
    config: RandomizationConfig, rng: np.random.Generator, c_cam: np.ndarray, radius: float
) -> list[LightParams]:
    lights = []
    cos_max = math.cos(math.radians(config.light_cone_deg))
    for _ in range(_randint(rng, config.n_lights_range)):
        kind = config.light_kinds[int(rng.integers(len(config.light_kinds)))]
        s = (
            float(rng.uniform(0.0, config.light_color_saturation))
            if config.light_color_saturation > 0
            else 0.0
        )
        color = (1.0 - s) * np.ones(3) + s * rng.uniform(0.0, 1.0, size=3)
        intensity = _u(rng, config.light_intensity_range)
        # a direction within the cone around +z (light travelling away from the camera into the scene)
        cz = float(rng.uniform(cos_max, 1.0))
        phi = float(rng.uniform(0.0, 2.0 * math.pi))
        sz = math.sqrt(max(0.0, 1.0 - cz * cz))
        travel = np.array([sz * math.cos(phi), sz * math.sin(phi), cz])
        if kind == "directional":
            pos = np.zeros(3)
            direction = travel
        else:
            dist = _u(rng, config.light_distance_range_diameters) * 2.0 * radius
            pos = c_cam - dist * travel
            direction = (c_cam - pos) / np.linalg.norm(c_cam - pos)
            intensity = intensity * dist * dist
        lights.append(
            LightParams(
                kind=kind,
                direction=direction.tolist(),
                position=pos.tolist(),
                color=color.tolist(),
                intensity=intensity,
            )
        )
    return lights


@functools.lru_cache(maxsize=256)
def _photo_groups(background_dir: str) -> tuple[tuple[str, ...], ...]:
    from keyloc.control.backgrounds import list_photo_groups

    return list_photo_groups(background_dir)


def _sample_background(config: RandomizationConfig, rng: np.random.Generator) -> BackgroundParams:
    use_photo = config.background_mode == "photos" or (
        config.background_mode == "mixed" and rng.uniform() < config.photo_probability
    )
    if use_photo:
        from keyloc.control.backgrounds import photo_size

        groups = _photo_groups(os.path.abspath(config.background_dir))
        group = groups[int(rng.integers(len(groups)))]
        rel = group[int(rng.integers(len(group)))]
        pw, ph = photo_size(os.path.join(config.background_dir, rel))
        cover = max(config.width / pw, config.height / ph)
        scale = cover * _u(rng, config.photo_scale_range)
        sw, sh = max(config.width, round(pw * scale)), max(config.height, round(ph * scale))
        x0 = int(rng.integers(0, sw - config.width + 1))
        y0 = int(rng.integers(0, sh - config.height + 1))
        flip = bool(rng.uniform() < config.photo_flip_probability)
        return BackgroundParams(kind="photo", path=rel, scale=scale, x0=x0, y0=y0, flip=flip)
    from keyloc.control.backgrounds import sample_procedural_params

    kind = config.procedural_kinds[int(rng.integers(len(config.procedural_kinds)))]
    seed = int(rng.integers(0, 2**31 - 1))
    return BackgroundParams(kind=kind, seed=seed, params=sample_procedural_params(kind, rng))


@functools.lru_cache(maxsize=64)
def _mesh_radius(path: str) -> float:
    import trimesh

    m = trimesh.load(path, force="mesh", process=False)
    v = np.asarray(m.vertices, dtype=np.float64)
    c = 0.5 * (v.min(axis=0) + v.max(axis=0))
    return float(np.linalg.norm(v - c, axis=1).max())


def _sample_extra_shape(
    config: RandomizationConfig, rng: np.random.Generator, role: str, target_radius: float
) -> tuple[str, list[float], str | None, float]:
    """(kind, size_m, path, bounding radius) of an extra object with bounding radius about target_radius."""
    if config.distractor_meshes and rng.uniform() < config.distractor_mesh_probability:
        path = config.distractor_meshes[int(rng.integers(len(config.distractor_meshes)))]
        scale = target_radius / _mesh_radius(path)
        return "mesh", [scale], path, target_radius
    kind = config.primitive_kinds[int(rng.integers(len(config.primitive_kinds)))]
    r = target_radius
    if kind == "box":
        e = rng.uniform(0.4, 1.0, size=3)
        e = e / np.linalg.norm(e) * 2.0 * r  # half-diagonal = r
        return kind, e.tolist(), None, r
    if kind == "sphere":
        return kind, [r], None, r
    # cylinder / capsule: radius rr, height h with bounding radius sqrt(rr^2 + (h/2)^2) (+ caps) ~ r
    rr = float(rng.uniform(0.2, 0.6)) * r
    if kind == "cylinder":
        h = 2.0 * math.sqrt(max(r * r - rr * rr, 1e-12))
    else:
        h = 2.0 * max(r - rr, 1e-6)
    return kind, [rr, h], None, r


def _sample_extras(
    config: RandomizationConfig,
    rng: np.random.Generator,
    K: np.ndarray,
    c_cam: np.ndarray,
    radius: float,
) -> list[ExtraObjectParams]:
    extras: list[ExtraObjectParams] = []
    n_occ = _randint(rng, config.n_occluders_range) if rng.uniform() < config.occluder_probability else 0
    for _ in range(n_occ):
        # a ray from the camera through a random point of the object's sphere; the occluder sits on it,
        # its sphere entirely in front of the object's sphere
        p = c_cam + radius * uniform_unit_vector(rng) * float(rng.uniform(0.0, 0.7))
        ray = p / np.linalg.norm(p)
        d_obj = float(np.linalg.norm(c_cam))
        size = _u(rng, config.occluder_size_range)
        # at distance s along the ray the object's apparent radius is radius * s / d_obj; the occluder's
        # bounding radius is size times that; its far side must stay nearer than d_obj - radius
        s_max = (d_obj - radius) / (1.0 + size * radius / d_obj)
        s_min = max(0.05, 0.3 * s_max)
        if s_max <= s_min:
            continue
        s = float(rng.uniform(s_min, 0.95 * s_max))
        r_occ = size * radius * s / d_obj
        kind, size_m, path, _ = _sample_extra_shape(config, rng, "occluder", r_occ)
        extras.append(_extra(config, rng, "occluder", kind, size_m, path, s * ray))
    for _ in range(_randint(rng, config.n_distractors_range)):
        r_d = _u(rng, config.distractor_size_range_diameters) * radius
        kind, size_m, path, _ = _sample_extra_shape(config, rng, "distractor", r_d)
        # anywhere in view at a depth near the object's, outside the object's sphere
        for _try in range(20):
            u = float(rng.uniform(0, config.width - 1))
            v = float(rng.uniform(0, config.height - 1))
            ray = np.linalg.solve(K, np.array([u, v, 1.0]))
            ray /= np.linalg.norm(ray)
            dist = float(np.linalg.norm(c_cam)) * float(rng.uniform(0.7, 1.6))
            pos = dist * ray
            if np.linalg.norm(pos - c_cam) > radius + r_d and pos[2] - r_d > 0.05:
                extras.append(_extra(config, rng, "distractor", kind, size_m, path, pos))
                break
    return extras


def _extra(config, rng, role, kind, size_m, path, pos) -> ExtraObjectParams:
    R = uniform_rotation(rng)
    color = rng.uniform(0.05, 1.0, size=3)
    tex = None
    if kind != "mesh" and rng.uniform() < config.primitive_texture_probability:
        tex = int(rng.integers(0, 2**31 - 1))
    return ExtraObjectParams(
        role=role,
        kind=kind,
        R=R.tolist(),
        t=np.asarray(pos).tolist(),
        size_m=list(size_m),
        color=color.tolist(),
        texture_seed=tex,
        path=path,
    )


def sample_prior(
    config: RandomizationConfig, rng: np.random.Generator, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, dict]:
    """The GT pose perturbed by the configured error model (see RandomizationConfig.prior_*)."""
    axis = uniform_unit_vector(rng)
    angle = math.radians(float(rng.uniform(0.0, config.prior_rot_max_deg)))
    dir_t = uniform_unit_vector(rng)
    r_t = config.prior_trans_ball_m * float(rng.uniform()) ** (1.0 / 3.0)
    dt = r_t * dir_t
    R_p = axis_angle_to_matrix(axis, angle) @ R
    return R_p, t + dt, {"axis": axis.tolist(), "angle_deg": math.degrees(angle), "dt_m": dt.tolist()}


def _sample_view_part(config: RandomizationConfig, rng: np.random.Generator):
    """The first draws of a frame, what a pool view depends on: intrinsics, rotation, position, lights, ambient."""
    K = _sample_K(config, rng)
    R, rot_info = _sample_rotation(config, rng)
    radius = float(config.object_radius_m)
    d, uv, c_cam = _sample_center(config, rng, K, radius)
    c_model = np.asarray(config.object_center_m, dtype=np.float64)
    t = c_cam - R @ c_model
    lights = _sample_lights(config, rng, c_cam, radius)
    a = _u(rng, config.ambient_range)
    return K, R, rot_info, d, uv, c_cam, t, lights, [a, a, a]


@dataclass
class ViewParams:
    """What a pool view of frame `index` depends on (sample_view): its K, pose, lights and ambient, the values
    sample_frame draws first (so they equal that frame's), without the background, extras and prior."""

    seed: int
    index: int
    width: int
    height: int
    K: np.ndarray  # [3, 3]
    R: np.ndarray  # [3, 3] T_cam_model
    t: np.ndarray  # [3]
    lights: list[LightParams]
    ambient: list[float]

    def K_array(self) -> np.ndarray:
        return self.K

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.R, self.t


def sample_view(config: RandomizationConfig, seed: int, index: int) -> ViewParams:
    """The part of sample_frame(config, seed, index) a pool view needs (the pool's frame sampler): the same
    values, drawn in the same order from the same generator, without drawing the rest of the frame."""
    if config.object_center_m is None or config.object_radius_m is None:
        raise ValueError(
            "RandomizationConfig.object_center_m/object_radius_m unset: use for_mesh(config, mesh)"
        )
    K, R, _, _, _, _, t, lights, ambient = _sample_view_part(config, frame_rng(seed, index))
    return ViewParams(int(seed), int(index), config.width, config.height, K, R, t, lights, ambient)


def sample_frame(config: RandomizationConfig, seed: int, index: int) -> FrameParams:
    """All randomized values of frame `index` of the dataset/stream seeded with `seed`.

    The draw order is fixed (intrinsics, rotation, position, lights, background, extras, prior), so changing
    one part of the config changes only the values drawn after it, and never another frame.
    """
    if config.object_center_m is None or config.object_radius_m is None:
        raise ValueError(
            "RandomizationConfig.object_center_m/object_radius_m unset: use for_mesh(config, mesh)"
        )
    rng = frame_rng(seed, index)
    K, R, rot_info, d, uv, c_cam, t, lights, ambient = _sample_view_part(config, rng)
    radius = float(config.object_radius_m)
    background = _sample_background(config, rng)
    extras = _sample_extras(config, rng, K, c_cam, radius)
    R_p, t_p, perr = sample_prior(config, rng, R, t)
    return FrameParams(
        seed=int(seed),
        index=int(index),
        width=config.width,
        height=config.height,
        K=K.tolist(),
        R=R.tolist(),
        t=t.tolist(),
        rotation=rot_info,
        distance_m=d,
        center_uv=uv.tolist(),
        lights=lights,
        ambient=ambient,
        background=background,
        extras=extras,
        prior_R=R_p.tolist(),
        prior_t=t_p.tolist(),
        prior_error=perr,
    )
