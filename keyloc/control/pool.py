"""Render the view pool (Control: render once, composite many). Format on disk: pool_format.py.

View `i` of a pool seeded with `seed` is frame `i` of the randomizer (`sample_frame(config, seed, i)`: the pose,
the intrinsics and the lights of the full frame, drawn by `sample_view`, which stops after them) with the object
alone, rendered only in a window around it:

- The window is the smallest square whose sides are multiples of 64 pixels that holds the projected convex hull
  of the mesh (plus 2 px), placed on llvmpipe's 64x64 tile grid of the full image (x0 = 0 mod 64, and the
  bottom edge on a multiple of 64 counted from the image's bottom, as GL counts). The window camera is the full
  camera with its principal point shifted by (x0, y0). Measured on Mesa llvmpipe: on the tile grid the window
  gives the full render's pixels except about 1 in 2,000 object pixels that differ by one grey level (its
  per-tile rounding); off the grid, up to 7 levels on 1 in 20. Depth agrees within 3e-6 m, the silhouette
  exactly. tests/test_pool.py holds both numbers.
- Ground truth: keypoints projected with the full K (exact, pinhole), visibility by ray casting against the
  object (keyloc.control.groundtruth.keypoint_ground_truth: 2 self-occluded, 3 visible), 0 where a
  keypoint falls outside the full image; the amodal box from the window's silhouette, which is never cut by the
  image border.
- Symmetric objects (`symmetries`, a keyloc.generate.symmetry.Symmetries): the view is rendered at the
  sampled pose, and its pose and keypoint labels (R, t, uv, z, vis) are those of the equivalent pose closest to
  the identity (symmetry.canonical_pose), so that views that look the same get the same labels. Without a
  declaration nothing changes (the same bytes), and the pool's identity gains a `symmetries` entry only with one.
- A view depends on (seed, index) only: the same view is the same bytes on every worker and after a resume.

`render_shards` renders and writes whole shards with one Renderer (the scene service's `render_pool` op and the
local workers of `keyloc generate --pool` both call it).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from keyloc.control.randomize import RandomizationConfig, sample_view
from keyloc.formats.pool import (
    POOL_FORMAT,
    POOL_VERSION,
    SHARD_SIZE,
    PoolView,
    finished_shards,
    shard_range,
    write_shard,
)
from keyloc.pixels import Vis

TILE = 64  # llvmpipe's rasterizer tile: windows on this grid reproduce the full render (module doc)


@dataclass
class PoolSpec:
    """What a pool's views depend on (its identity): the object, the keypoints, the randomization, the seed."""

    mesh_sha256: str
    units: str
    keypoints_sha256: str
    config: dict  # RandomizationConfig.to_json(), object geometry filled in (for_mesh)
    seed: int
    # a declared symmetry's Symmetries.transforms_json() (the labels depend on it); None: none declared
    symmetries: dict | None = None

    def identity(self) -> dict:
        out = {
            "seed": int(self.seed),
            "randomization": self.config,
            "mesh_sha256": self.mesh_sha256,
            "units": self.units,
            "keypoints_sha256": self.keypoints_sha256,
            "window": f"per view, square, {TILE}-px tile grid",
        }
        if self.symmetries is not None:
            out["symmetries"] = self.symmetries
        return out


def hull_vertices(mesh) -> np.ndarray:
    """[N, 3] vertices of the mesh's convex hull (its silhouette lies inside their projection)."""
    try:
        return np.asarray(mesh.convex_hull.vertices, np.float64)
    except Exception:  # a degenerate (flat) mesh: all vertices
        return np.asarray(mesh.vertices, np.float64)


def view_window(
    hull: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int
) -> tuple[int, int, int]:
    """(x0, y0, S): the top-left full-image pixel and side of the window (module doc)."""
    from keyloc.camera import project

    uv, z = project(hull, K, R, t)
    if not np.all(z > 0):
        raise ValueError("the object crosses the camera plane: no window holds it")
    umin, vmin = np.floor(uv.min(axis=0)) - 2
    umax, vmax = np.ceil(uv.max(axis=0)) + 2
    x0 = TILE * math.floor(umin / TILE)
    x1 = TILE * math.ceil((umax + 1) / TILE)
    # rows: the window's bottom edge (height - y1, counted from the image's bottom) on the tile grid
    y1 = height - TILE * math.floor((height - (vmax + 1)) / TILE)
    y0 = height - TILE * math.ceil((height - vmin) / TILE)
    side = max(x1 - x0, y1 - y0)
    return int(x0), int(y1 - side), int(side)


def render_view(
    renderer, config: RandomizationConfig, seed: int, index: int, mesh, hull, kp_xyz, symmetries=None
) -> PoolView:
    """View `index` of the pool (module doc), rendered with `renderer` (any size; it is resized per window);
    with `symmetries` its labels are taken under the canonical equivalent pose (module doc)."""
    from keyloc.camera import project
    from keyloc.control.groundtruth import frame_lights, inside_image, keypoint_ground_truth
    from keyloc.render.renderer import SceneObject

    p = sample_view(config, seed, index)  # frame `index`'s pose, intrinsics and lights, nothing else
    K = p.K_array()
    R, t = p.pose()
    W, H = p.width, p.height
    x0, y0, S = view_window(hull, K, R, t, W, H)
    Kw = K.copy()
    Kw[0, 2] -= x0
    Kw[1, 2] -= y0
    obj = [SceneObject(mesh=mesh, R=R, t=t)]
    res = renderer.render(
        obj, Kw, lights=frame_lights(p), ambient=tuple(p.ambient), bg_color=(0, 0, 0), width=S, height=S
    )
    if symmetries is not None:  # the same image; the labels of its canonical equivalent pose
        from keyloc.generate.symmetry import canonical_pose

        R, t = canonical_pose(R, t, symmetries)
        obj = [SceneObject(mesh=mesh, R=R, t=t)]
    mask = res.depth > 0
    rows = np.flatnonzero(mask.any(axis=1))  # the silhouette's rows and columns (cheaper than np.nonzero)
    cols = np.flatnonzero(mask.any(axis=0))
    uv, z = project(kp_xyz, K, R, t)
    if len(cols) == 0:
        rgba = np.zeros((0, 0, 4), np.uint8)
        box = np.array([-1.0, -1.0, -1.0, -1.0])
        origin = (0, 0)
        vis = np.zeros(len(kp_xyz), np.int64)
    else:
        xa, xb, ya, yb = int(cols[0]), int(cols[-1]), int(rows[0]), int(rows[-1])
        if xa == 0 or ya == 0 or xb == S - 1 or yb == S - 1:
            raise RuntimeError(f"view {index}: the silhouette touches its window (a bug in view_window)")
        # the patch: RGB (black off the silhouette: premultiplied) and alpha 255 on it; cv2 interleaves the
        # channels 8x faster than numpy's strided copy
        rgba = cv2.cvtColor(np.ascontiguousarray(res.rgb[ya : yb + 1, xa : xb + 1]), cv2.COLOR_RGB2RGBA)
        rgba[..., 3] = mask[ya : yb + 1, xa : xb + 1].view(np.uint8) * np.uint8(255)
        origin = (x0 + xa, y0 + ya)
        box = np.array([x0 + xa, y0 + ya, x0 + xb, y0 + yb], np.float64)
        _, _, vis = keypoint_ground_truth(kp_xyz, R, t, Kw, obj, res.instance, 0)
        vis = np.where((z > 0) & inside_image(uv, W, H), vis, Vis.OUTSIDE).astype(np.int64)
    return PoolView(
        index=int(index),
        rgba=rgba,
        origin=origin,
        image_size=(W, H),
        K=K,
        R=R,
        t=t,
        uv=np.where(np.isfinite(uv), uv, 0.0),
        z=z,
        vis=vis,
        box=box,
        px_count=int(np.count_nonzero(mask)),
    )


class ViewRenderer:
    """One object, keypoint set and randomization, with its Renderer: renders views and whole shards."""

    def __init__(
        self, mesh, kp_xyz: np.ndarray, config: RandomizationConfig, seed: int, symmetries=None
    ) -> None:
        from keyloc.generate.symmetry import as_symmetries
        from keyloc.render.renderer import Renderer

        self.mesh = mesh
        self.hull = hull_vertices(mesh)
        self.kp = np.asarray(kp_xyz, np.float64).reshape(-1, 3)
        self.config = config
        self.seed = int(seed)
        self.symmetries = as_symmetries(symmetries)  # None: asymmetric (no declaration, or an empty one)
        self.renderer = Renderer(2 * TILE, 2 * TILE)

    def view(self, index: int) -> PoolView:
        return render_view(
            self.renderer, self.config, self.seed, index, self.mesh, self.hull, self.kp, self.symmetries
        )

    def shard(self, root: str | Path, shard: int, n_views: int) -> int:
        """Render and write shard `shard` of an n_views pool; returns the views written."""
        views = [self.view(i) for i in shard_range(shard, n_views)]
        write_shard(root, shard, views)
        return len(views)

    def close(self) -> None:
        self.renderer.close()


def pool_manifest(spec: PoolSpec, n_views: int, lm, kp_json: dict, keyloc_version: str) -> dict:
    """The manifest.json of a pool (pool_format module doc)."""
    from keyloc.convert.crop import bounding_sphere

    cfg = spec.config
    c, r = bounding_sphere(lm.mesh.vertices)
    return {
        "format": POOL_FORMAT,
        "version": POOL_VERSION,
        "keyloc_version": keyloc_version,
        "identity": spec.identity(),
        "n_views": int(n_views),
        "shard_size": SHARD_SIZE,
        "image_size": [int(cfg["width"]), int(cfg["height"])],
        "object": {
            "mesh_path": str(lm.path),
            "mesh_sha256": lm.sha256,
            "units_in_file": lm.units_chosen,
            "diameter_m": float(lm.diameter),
            "sphere_centre_m": [float(v) for v in c],
            "sphere_radius_m": float(r),
            "hull_m": hull_vertices(lm.mesh).tolist(),
        },
        "keypoints": {
            "file": "keypoints.json",
            "sha256": kp_json["sha256"],
            "names": [k["name"] for k in kp_json["keypoints"]],
        },
        "conventions": {
            "camera": "OpenCV: x right, y down, z forward; pixel (u, v) = (column, row), integers at pixel centres",
            "pose": "R, t: x_cam = R x_model + t (T_cam_model)",
            "vis": {"0": "outside the image", "2": "self-occluded", "3": "visible"},
            "box": "[x_min, y_min, x_max, y_max], pixel centres of the whole silhouette",
            "patch": "RGBA PNG, alpha 255 on the silhouette; rgba[0, 0] is full-image pixel origin",
        },
        "units": {"t": "m", "z": "m", "uv": "px", "K": "px"},
    }


def pending_shards(root: str | Path, n_views: int) -> list[int]:
    done = finished_shards(root)
    return [s for s in range((n_views + SHARD_SIZE - 1) // SHARD_SIZE) if s not in done]


def render_shards(vr: ViewRenderer, root: str | Path, shards: list[int], n_views: int, on_shard=None) -> dict:
    """Render the given shards that are not finished yet; returns {"views", "shards", "skipped", "seconds"}."""
    done = finished_shards(root)
    t0 = time.perf_counter()
    views = rendered = skipped = 0
    for s in shards:
        if s in done:
            skipped += 1
            continue
        views += vr.shard(root, s, n_views)
        rendered += 1
        if on_shard is not None:
            on_shard(s)
    return {"views": views, "shards": rendered, "skipped": skipped, "seconds": time.perf_counter() - t0}
