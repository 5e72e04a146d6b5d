"""Render one randomized frame (a FrameParams) and compute its exact ground truth.

Every piece of ground truth comes from single-sample passes (keyloc.render.renderer does that; anti-aliasing, when
asked, only changes the RGB):
- depth: the scene's depth buffer (metres along z, 0 where nothing is drawn; distractors included);
- mask_visib: the instance buffer equals the target (what the camera really sees of it);
- mask: the target's depth rendered alone (`Renderer.render_depth`), i.e. its whole silhouette in the image;
- bbox_obj / px_count_all: from the silhouette on a 3x canvas (the image in the middle), like bop_toolkit's
  calc_gt_info.py, so that the truncated part counts; the big pass runs only when the silhouette touches the
  image border, as otherwise it adds nothing;
- bbox_visib / px_count_visib from mask_visib; px_count_valid = silhouette pixels with depth (all of them, in a
  render); visib_fract = px_count_visib / px_count_all; boxes are [x, y, w, h] with w = max - min (bop_toolkit's
  calc_2d_bbox), and [-1, -1, -1, -1] when nothing of the object is visible (bop_toolkit does the same);
- keypoints: uv, camera z and exact visibility codes by ray casting (see keypoint_ground_truth).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import trimesh

from keyloc.control.backgrounds import random_texture, render_background
from keyloc.control.randomize import FrameParams
from keyloc.pixels import on_image

EMPTY_BOX = [-1, -1, -1, -1]


@dataclass
class InstanceGT:
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    mask: np.ndarray  # bool HxW, full silhouette in the image
    mask_visib: bool | np.ndarray  # bool HxW, visible part
    bbox_obj: list[int]
    bbox_visib: list[int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float
    uv: np.ndarray  # (K, 2) float64
    z_m: np.ndarray  # (K,) float64 camera-frame depth of each keypoint
    vis: np.ndarray  # (K,) int codes: 0 outside, 1 occluded by another object, 2 self-occluded, 3 visible
    prior_R: np.ndarray | None = None
    prior_t: np.ndarray | None = None
    prior_uv: np.ndarray | None = None  # keypoints projected with the prior pose
    prior_valid: np.ndarray | None = None  # bool: in front of the camera and inside the image


@dataclass
class FrameGT:
    index: int
    rgb: np.ndarray  # uint8 HxWx3
    depth: np.ndarray  # float32 HxW metres
    instance: np.ndarray  # int32 HxW, 1 = the target, 2.. = extras in params.extras order
    K: np.ndarray
    instances: list[InstanceGT]
    params: FrameParams
    face_id: np.ndarray | None = None  # int32 HxW face index in the hit object's mesh (want_face_id only)


def bbox_from_mask(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> list[int]:
    """[x, y, w, h] of the True pixels with w = x_max - x_min (bop_toolkit calc_2d_bbox); EMPTY_BOX if none.
    `offset` (x, y) is subtracted, for masks rendered on a bigger canvas."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return list(EMPTY_BOX)
    x0, y0 = int(xs.min()) - offset[0], int(ys.min()) - offset[1]
    return [x0, y0, int(xs.max()) - offset[0] - x0, int(ys.max()) - offset[1] - y0]


# ---------------------------------------------------------------------------------------------------------
# extra objects


def _spherical_uv(v: np.ndarray) -> np.ndarray:
    r = np.linalg.norm(v, axis=1) + 1e-12
    u = np.arctan2(v[:, 1], v[:, 0]) / (2 * math.pi) + 0.5
    w = np.arccos(np.clip(v[:, 2] / r, -1.0, 1.0)) / math.pi
    return np.column_stack([u, w])


@functools.lru_cache(maxsize=16)
def _load_extra_mesh(path: str) -> trimesh.Trimesh:
    m = trimesh.load(path, force="mesh", process=False)
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise ValueError(f"distractor mesh {path!r} holds no triangles")
    return m


def extra_mesh(extra) -> trimesh.Trimesh:
    """The trimesh (metres, centred on its own origin) of an ExtraObjectParams record."""
    kind, s = extra.kind, extra.size_m
    if kind == "mesh":
        base = _load_extra_mesh(extra.path)
        m = base.copy()
        v = np.asarray(m.vertices, dtype=np.float64)
        c = 0.5 * (v.min(axis=0) + v.max(axis=0))
        m.vertices = (v - c) * float(s[0])
        return m
    if kind == "box":
        m = trimesh.creation.box(extents=s)
    elif kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=s[0])
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=s[0], height=s[1], sections=24)
    elif kind == "capsule":
        m = trimesh.creation.capsule(height=s[1], radius=s[0], count=[16, 16])
    else:
        raise ValueError(f"unknown extra object kind {kind!r}")
    if extra.texture_seed is not None:
        from PIL import Image

        m = m.unmerge_vertices() or m
        tex = random_texture(extra.texture_seed)
        uv = _spherical_uv(np.asarray(m.vertices))
        material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(tex))
        m.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    else:
        c = np.clip(np.rint(np.asarray(extra.color) * 255), 0, 255).astype(np.uint8)
        m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.tile([*c, 255], (len(m.vertices), 1)))
    return m


# ---------------------------------------------------------------------------------------------------------
# the frame


KEYPOINT_EPS_M = 1e-5


def keypoint_ground_truth(
    xyz: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    objects: list,
    instance: np.ndarray,
    target_index: int = 0,
    eps: float = KEYPOINT_EPS_M,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(uv (K, 2), z (K,), vis (K,)) of keypoints xyz (model frame) of objects[target_index] posed at (R, t).

    Visibility is exact, not a depth-buffer comparison: the ray from the camera centre to each keypoint is cast
    (embree, then the exact float64 face-plane hit; keyloc.generate.raycast) against every object in its
    model frame. With d the keypoint's distance from the camera centre:
    - 0: behind the camera or outside the image ([-0.5, W - 0.5) x [-0.5, H - 0.5));
    - 2: the target itself is hit before d - eps (self-occluded);
    - 1: another object is hit before d - eps;
    - otherwise the nearest pixel decides, so that the codes agree with the masks: 3 if it shows the target
      (the visible mask), 1 if it shows another object, 2 if it shows the background (the keypoint lies within
      half a pixel of the target's silhouette, and the pixel centre's ray misses the target).
    eps (1e-5 m) absorbs keypoints stored slightly off the surface (keypoint files round xyz to 1e-9 m).
    Depth and masks elsewhere come from the render; a keypoint coded 3 is the first surface on its ray, so its
    z matches the depth image interpolated at (u, v) (tested to 1e-5 m).
    """
    from keyloc.camera import project
    from keyloc.generate.raycast import cast_rays

    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    uv, z = project(xyz, K, R, t)
    H, W = instance.shape
    inside = (z > 0) & inside_image(uv, W, H)
    vis = np.zeros(len(z), dtype=np.int64)
    idx = np.nonzero(inside)[0]
    if len(idx):
        X = xyz[idx] @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(3)
        dist = np.linalg.norm(X, axis=1)
        dirs = X / dist[:, None]
        s_self = np.full(len(idx), np.inf)
        s_other = np.full(len(idx), np.inf)
        for j, o in enumerate(objects):
            Rj = np.asarray(o.R, np.float64)
            tj = np.asarray(o.t, np.float64).reshape(3)
            res = cast_rays(o.mesh, (-Rj.T @ tj)[None, :], dirs @ Rj)
            s = np.where(res.hit, res.z, np.inf)
            if j == target_index:
                s_self = s
            else:
                s_other = np.minimum(s_other, s)
        iu = np.floor(uv[idx, 0] + 0.5).astype(int)
        iv = np.floor(uv[idx, 1] + 0.5).astype(int)
        pix = instance[iv, iu]
        code = np.where(pix == target_index + 1, 3, np.where(pix > 0, 1, 2))
        code = np.where(s_other < dist - eps, 1, code)
        code = np.where(s_self < dist - eps, 2, code)
        vis[idx] = code
    uv = np.where(np.isfinite(uv), uv, 0.0)
    return uv, z, vis


def extra_objects(params) -> list:
    """The frame's distractors and occluders as SceneObjects (obj_id 1000 + k)."""
    from keyloc.render.renderer import SceneObject

    return [
        SceneObject(mesh=extra_mesh(e), R=np.asarray(e.R), t=np.asarray(e.t), obj_id=1000 + k)
        for k, e in enumerate(params.extras)
    ]


def frame_lights(params) -> list:
    """The frame's recorded lights as renderer Lights."""
    from keyloc.render.renderer import Light

    return [
        Light(
            kind=li.kind,
            direction=np.asarray(li.direction),
            position=np.asarray(li.position),
            color=np.asarray(li.color),
            intensity=float(li.intensity),
        )
        for li in params.lights
    ]


def _silhouette_counts(
    renderer, target: list, K: np.ndarray, W: int, H: int, mask: np.ndarray, mask_visib: np.ndarray
) -> dict:
    """InstanceGT's boxes, pixel counts and visible fraction, as bop_toolkit's calc_gt_info computes them: an
    object that touches the image border is rendered alone again on a 3x canvas for its full silhouette."""
    px_count_visib = int(mask_visib.sum())
    px_in_image = int(mask.sum())
    touches_border = bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())
    if touches_border:
        # the 3x canvas of bop_toolkit's calc_gt_info: the image sits at offset (W, H)
        Kb = K.copy()
        Kb[0, 2] += W
        Kb[1, 2] += H
        renderer.resize(3 * W, 3 * H)
        try:
            big = renderer.render_depth(target, Kb) > 0
        finally:
            renderer.resize(W, H)
        px_count_all = int(big.sum())
        box_full = bbox_from_mask(big, offset=(W, H))
    else:
        px_count_all = px_in_image
        box_full = bbox_from_mask(mask)
    visib_fract = px_count_visib / px_count_all if px_count_all > 0 else 0.0
    return {
        "bbox_obj": box_full if px_count_visib > 0 else list(EMPTY_BOX),
        "bbox_visib": bbox_from_mask(mask_visib),
        "px_count_all": px_count_all,
        "px_count_valid": px_in_image,
        "px_count_visib": px_count_visib,
        "visib_fract": float(visib_fract),
    }


def _prior_keypoints(
    params: FrameParams, keypoints_xyz: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The prior pose (Rp, tp) and the keypoints projected with it: prior_uv (0 where not finite) and
    prior_valid (in front of the camera and on the image)."""
    from keyloc.camera import project

    Rp, tp = params.prior_pose()
    prior_uv, prior_z = project(keypoints_xyz, K, Rp, tp)
    prior_valid = (prior_z > 0) & inside_image(prior_uv, params.width, params.height)
    prior_uv = np.where(np.isfinite(prior_uv), prior_uv, 0.0)
    return Rp, tp, prior_uv, prior_valid


def render_frame(
    renderer,
    params: FrameParams,
    target_mesh: trimesh.Trimesh,
    keypoints_xyz: np.ndarray,
    *,
    obj_id: int = 1,
    background_dir: str | None = None,
    antialias: bool = False,
    shadows: bool = False,
    want_face_id: bool = False,
) -> FrameGT:
    """Render `params` with `renderer` (a keyloc.render.renderer.Renderer of params' image size) and compute
    the ground truth of the target (`target_mesh` at params.R, params.t, with keypoints_xyz in its frame)."""
    from keyloc.render.renderer import SceneObject

    W, H = params.width, params.height
    K = params.K_array()
    R, t = params.pose()
    objects = [SceneObject(mesh=target_mesh, R=R, t=t, obj_id=obj_id)]
    objects += extra_objects(params)
    lights = frame_lights(params)
    background = render_background(params.background, W, H, background_dir)
    res = renderer.render(
        objects,
        K,
        lights=lights,
        ambient=tuple(params.ambient),
        background=background,
        rgb=True,
        antialias=antialias,
        shadows=shadows,
        want_face_id=want_face_id,
        width=W,
        height=H,
    )
    mask_visib = res.instance == 1
    # alone, the object's silhouette is its visible part; with extras it needs its own depth pass
    mask = renderer.render_depth(objects[:1], K) > 0 if len(objects) > 1 else mask_visib

    counts = _silhouette_counts(renderer, objects[:1], K, W, H, mask, mask_visib)
    uv, z, vis = keypoint_ground_truth(keypoints_xyz, R, t, K, objects, res.instance, 0)
    Rp, tp, prior_uv, prior_valid = _prior_keypoints(params, keypoints_xyz, K)
    inst = InstanceGT(
        obj_id=obj_id,
        R=R,
        t=t,
        mask=mask,
        mask_visib=mask_visib,
        **counts,
        uv=uv,
        z_m=z,
        vis=vis,
        prior_R=Rp,
        prior_t=tp,
        prior_uv=prior_uv,
        prior_valid=prior_valid,
    )
    return FrameGT(
        index=params.index,
        rgb=res.rgb,
        depth=res.depth,
        instance=res.instance,
        K=K,
        instances=[inst],
        params=params,
        face_id=res.face_id,
    )


def inside_image(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """True where (u, v) lies on the image: pixel centres 0..W-1, so the image spans [-0.5, W - 0.5)."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(uv).all(axis=1) & on_image(uv, width, height)
