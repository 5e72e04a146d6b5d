"""Keypoint seeders: random, fps, orb, sift, surf (or doh), imported.

Every seeder returns N distinct points on the mesh surface, at least `min_spacing_m` apart (default 2 % of the
diameter), reproducible from `seed`, each with its face normal and its `source`.

Views: V cameras on a Fibonacci sphere around the mesh's bounding-box centre (randomly rotated by the seed),
looking at the centre, 480x480 px, f = 500 px, at the distance where the bounding sphere fills 70 % of the image.

- `random`: area-weighted surface samples (trimesh.sample.sample_surface) kept if visible from at least one view
  (the first raycast hit from the camera centre towards the point is the point itself), taken in seeded random
  order, each accepted when it is `min_spacing_m` from all accepted ones.
- `fps`: farthest-point sampling over the same visible samples (PVNet samples mesh vertices; we sample the
  surface so that large flat faces count), starting from a seeded random sample.
- `orb`, `sift`: OpenCV detectors on the V rendered views (textured, lit by a headlight plus ambient light),
  lifted to 3D by raycasting each keypoint's pixel. Detections within 2 px of the mask boundary, or within 2 px
  of a depth step larger than 1 % of the diameter, are dropped (silhouette and crease edges are unstable).
  Picks are spread over the object (PnP is poorly conditioned by clustered points; the strongest responses alone
  can all lie on one textured end): the candidates are split into N regions around N farthest-point centres
  (the first at the strongest detection), and each round takes, region by region, the strongest remaining
  candidate of each region that keeps the spacing rule. Should the picks still span less than half the mesh
  diameter while two candidates lie that far apart, the two weakest picks make way for that farthest pair.
- `surf`: OpenCV's SURF when `cv2.xfeatures2d.SURF_create` works (pip's opencv lacks xfeatures2d; contrib
  builds raise without OPENCV_ENABLE_NONFREE); otherwise the determinant-of-Hessian detector SURF approximates
  (scikit-image `hessian_matrix_det`, box-filter approximation as in SURF, 3 scales), with `source: "doh"`.
- A detector that finds fewer than N usable points (a textureless mesh) is topped up with `fps` points, which
  keep `source: "fps"`, and a warning says so.
- `imported`: a given 3D list (metres), snapped to the closest surface point (warning with the largest snap).

`keypoint_spread` measures a set: its span (largest distance between two keypoints) and RMS radius about the
centroid, in metres and as fractions of the diameter; the seed op and `keyloc seed` report it, and a detector set
spanning under half the diameter comes with a warning.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy import ndimage

from keyloc.generate.raycast import raycast, visible_from
from keyloc.geometry import uniform_rotation
from keyloc.keypoints import Keypoint, KeypointSet, MeshRef, Seeder
from keyloc.pixels import MM_PER_M, intrinsics

METHODS = ("random", "fps", "orb", "sift", "surf")
VIEW_SIZE = 480
VIEW_F = 500.0
EDGE_PX = 2
DEPTH_STEP_FRAC = 0.01
MIN_SPAN_FRACTION = 0.5  # detector picks should span at least this fraction of the diameter (where possible)


class SeedError(ValueError):
    """Seeding cannot give N points under the constraints (for example, a min spacing too large)."""


@dataclass
class View:
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    center: np.ndarray  # camera centre in the model frame


def default_min_spacing(diameter: float) -> float:
    return 0.02 * diameter


def sample_views(
    mesh: trimesh.Trimesh, n_views: int, rng: np.random.Generator, size: int = VIEW_SIZE
) -> list[View]:
    """n_views look-at cameras on a seeded, randomly rotated Fibonacci sphere around the mesh."""
    b = np.asarray(mesh.bounds, np.float64)
    c = (b[0] + b[1]) / 2
    radius = float(np.linalg.norm(b[1] - b[0]) / 2)
    dist = radius / (0.7 * (size / 2) / VIEW_F)
    K = intrinsics(VIEW_F, VIEW_F, (size - 1) / 2, (size - 1) / 2)
    i = np.arange(n_views) + 0.5
    phi = np.arccos(1 - 2 * i / n_views)
    theta = np.pi * (1 + 5**0.5) * i
    dirs = np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])
    dirs = dirs @ uniform_rotation(rng).T
    views = []
    for d in dirs:
        center = c + dist * d
        z = -d  # camera looks at the centre
        up = rng.normal(size=3)
        x = np.cross(z, up)
        if np.linalg.norm(x) < 1e-6:
            x = np.cross(z, [1.0, 0, 0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in the model frame
        views.append(View(K=K, R=R, t=-R @ center, center=center))
    return views


def visible_samples(
    mesh: trimesh.Trimesh, views: list[View], n_samples: int, rng: np.random.Generator, diameter: float
) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface samples visible from at least one view: (points (M, 3), face index (M,))."""
    pts, faces = trimesh.sample.sample_surface(mesh, n_samples, seed=int(rng.integers(2**31)))
    pts = np.asarray(pts, np.float64)
    seen = np.zeros(len(pts), bool)
    eps = 1e-4 * diameter
    for v in views:
        todo = ~seen
        if not todo.any():
            break
        seen[todo] = visible_from(mesh, pts[todo], v.center, eps)
    return pts[seen], np.asarray(faces)[seen]


def greedy_spaced(points: np.ndarray, order: np.ndarray, n: int, spacing: float, chosen=None) -> list[int]:
    """Indices (into points) taken in `order`, each at least `spacing` from all taken (and from `chosen`)."""
    taken: list[int] = []
    ref = np.zeros((0, 3)) if chosen is None else np.asarray(chosen, np.float64).reshape(-1, 3)
    for i in order:
        p = points[i]
        if len(ref) and np.min(np.linalg.norm(ref - p, axis=1)) < spacing:
            continue
        taken.append(int(i))
        ref = np.vstack([ref, p])
        if len(taken) == n:
            break
    return taken


def farthest_point_sampling(points: np.ndarray, n: int, start: int, chosen=None) -> list[int]:
    """Greedy FPS: repeatedly take the point farthest from everything taken so far (and from `chosen`)."""
    d = np.full(len(points), np.inf)
    taken: list[int] = []
    if chosen is not None and len(chosen):
        for c in np.asarray(chosen).reshape(-1, 3):
            d = np.minimum(d, np.linalg.norm(points - c, axis=1))
        start = int(np.argmax(d))
    for _ in range(min(n, len(points))):
        taken.append(start)
        d = np.minimum(d, np.linalg.norm(points - points[start], axis=1))
        start = int(np.argmax(d))
    return taken


def _pairwise_max(x: np.ndarray) -> tuple[float, int, int]:
    """(distance, i, j) of the farthest pair of points x (N, 3), exact (over the convex hull's vertices)."""
    from scipy.spatial import ConvexHull, QhullError

    idx = np.arange(len(x))
    if len(x) > 4:
        try:
            idx = ConvexHull(x).vertices
        except QhullError:  # flat or degenerate: all pairs (a few thousand points at most)
            pass
    p = x[idx]
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    return float(d[i, j]), int(idx[i]), int(idx[j])


def keypoint_spread(xyz: np.ndarray, diameter: float) -> dict:
    """How far a keypoint set spreads over the object: `span_m` (the largest distance between two keypoints),
    `rms_radius_m` (RMS distance from their centroid), and both as fractions of the mesh diameter."""
    x = np.asarray(xyz, np.float64).reshape(-1, 3)
    span = _pairwise_max(x)[0] if len(x) > 1 else 0.0
    rms = float(np.sqrt(((x - x.mean(axis=0)) ** 2).sum(axis=1).mean())) if len(x) else 0.0
    return {
        "span_m": span,
        "span_fraction": span / diameter if diameter > 0 else 0.0,
        "rms_radius_m": rms,
        "rms_radius_fraction": rms / diameter if diameter > 0 else 0.0,
    }


def spread_picks(
    points: np.ndarray, response: np.ndarray, n: int, spacing: float, diameter: float
) -> list[int]:
    """Indices of up to n candidates, strong and spread over the object (module docstring: regions around n
    farthest-point centres, the strongest spaced candidate of each region per round; the farthest candidate pair
    swapped in when the picks span under MIN_SPAN_FRACTION of the diameter)."""
    order = np.argsort(-response, kind="stable")
    if len(points) <= n:
        return greedy_spaced(points, order, n, spacing)
    centres = farthest_point_sampling(points, n, int(order[0]))
    region = np.argmin(np.linalg.norm(points[:, None] - points[centres][None], axis=-1), axis=1)
    queues = [[int(i) for i in order if region[i] == r] for r in range(len(centres))]
    taken: list[int] = []
    ref = np.zeros((0, 3))
    while len(taken) < n and any(queues):
        progressed = False
        # regions in the order of their best remaining response
        for q in sorted((q for q in queues if q), key=lambda q: -response[q[0]]):
            while q:
                i = q.pop(0)
                if not len(ref) or np.min(np.linalg.norm(ref - points[i], axis=1)) >= spacing:
                    taken.append(i)
                    ref = np.vstack([ref, points[i]])
                    progressed = True
                    break
            if len(taken) == n:
                break
        if not progressed:
            break
    if len(taken) >= 2 and _pairwise_max(points[taken])[0] < MIN_SPAN_FRACTION * diameter:
        far, a, b = _pairwise_max(points)
        if far >= MIN_SPAN_FRACTION * diameter:
            keep = sorted(taken, key=lambda i: -response[i])[: max(0, len(taken) - 2)]
            kept = [i for i in keep if min(np.linalg.norm(points[i] - points[[a, b]], axis=1)) >= spacing]
            taken = [a, b, *kept]
    return taken


def surf_detector():
    """cv2 SURF if this OpenCV build really has it (contrib + non-free), else None."""
    try:
        det = cv2.xfeatures2d.SURF_create(400)
        det.detect(np.zeros((32, 32), np.uint8), None)
        return det
    except (AttributeError, cv2.error):
        return None


def _detect(method: str, gray: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """(uv (M, 2), response (M,), source) of detections inside mask."""
    m8 = mask.astype(np.uint8) * 255
    if method in ("orb", "sift") or (method == "surf" and surf_detector() is not None):
        det = {
            "orb": lambda: cv2.ORB_create(nfeatures=500),
            "sift": lambda: cv2.SIFT_create(nfeatures=500),
        }.get(method, surf_detector)()
        kps = det.detect(gray, m8)
        if not kps:
            return np.zeros((0, 2)), np.zeros(0), method
        uv = np.array([k.pt for k in kps], np.float64)
        return uv, np.array([k.response for k in kps], np.float64), method
    # determinant of Hessian (SURF's detector, box-filter approximation), scale-normalised, 3 scales
    from skimage.feature import hessian_matrix_det, peak_local_max

    g = gray.astype(np.float64) / 255.0
    best = np.zeros_like(g)
    for s in (1.6, 2.4, 3.6):
        best = np.maximum(best, np.abs(hessian_matrix_det(g, sigma=s)) * s**4)
    peaks = peak_local_max(
        best, min_distance=3, threshold_rel=0.02, labels=mask.astype(np.int32), num_peaks=500
    )
    if len(peaks) == 0:
        return np.zeros((0, 2)), np.zeros(0), "doh"
    return peaks[:, ::-1].astype(np.float64), best[peaks[:, 0], peaks[:, 1]], "doh"


def detector_candidates(mesh, views: list[View], method: str, diameter: float, renderer) -> tuple:
    """Detections on rendered views, filtered at silhouettes and depth steps, raycast to the model frame.

    Returns (xyz (M, 3), normal (M, 3), response (M,), source)."""
    from keyloc.render.renderer import Light, SceneObject

    xyz, nrm, resp, source = [], [], [], method
    step = DEPTH_STEP_FRAC * diameter
    win = 2 * EDGE_PX + 1
    for v in views:
        res = renderer.render(
            [SceneObject(mesh, v.R, v.t)],
            v.K,
            lights=[Light("directional", direction=np.array([0.0, 0.0, 1.0]), intensity=2.5)],
            ambient=(0.5, 0.5, 0.5),
            width=VIEW_SIZE,
            height=VIEW_SIZE,
        )
        mask = res.instance > 0
        if not mask.any():
            continue
        # more than EDGE_PX from the background, and no depth step > 1 % of the diameter within EDGE_PX
        inner = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5) > EDGE_PX
        d = res.depth.astype(np.float64)
        flat = (ndimage.maximum_filter(d, size=win) - ndimage.minimum_filter(d, size=win)) <= step
        keep_mask = inner & flat
        gray = cv2.cvtColor(res.rgb, cv2.COLOR_RGB2GRAY)
        uv, r, source = _detect(method, gray, mask)
        if not len(uv):
            continue
        px = np.clip(np.rint(uv), 0, VIEW_SIZE - 1).astype(int)
        ok = keep_mask[px[:, 1], px[:, 0]]
        uv, r = uv[ok], r[ok]
        if not len(uv):
            continue
        rc = raycast(mesh, v.K, v.R, v.t, uv)
        xyz.append(rc.xyz[rc.hit])
        nrm.append(rc.normal[rc.hit])
        resp.append(r[rc.hit])
    if not xyz:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), source
    return np.vstack(xyz), np.vstack(nrm), np.concatenate(resp), source


def _names(n: int) -> list[str]:
    width = max(2, len(str(n - 1)))
    return [f"kp{i:0{width}d}" for i in range(n)]


def _detector_keypoints(
    loaded,
    method: str,
    n: int,
    vs: list[View],
    spacing: float,
    renderer,
    pts: np.ndarray,
    pt_normals: np.ndarray,
    views: int,
) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """Keypoints of a detector method: spread picks among its raycast detections over the views `vs` (rendered
    with `renderer`, or a Renderer of its own), topped up by fps over the visible samples `pts` (normals
    `pt_normals`) when too few fit. Returns xyz, normals, sources and warnings."""
    warnings: list[str] = []
    own_renderer = renderer is None
    if own_renderer:
        from keyloc.render.renderer import Renderer

        renderer = Renderer(VIEW_SIZE, VIEW_SIZE)
    try:
        cx, cn, cr, source = detector_candidates(loaded.mesh, vs, method, loaded.diameter, renderer)
    finally:
        if own_renderer:
            renderer.close()
    idx = spread_picks(cx, cr, n, spacing, loaded.diameter)
    xyz, normals, sources = cx[idx], cn[idx], [source] * len(idx)
    if len(idx) >= 2:
        got = keypoint_spread(xyz, loaded.diameter)["span_fraction"]
        if got < MIN_SPAN_FRACTION:
            allowed = _pairwise_max(cx)[0] / loaded.diameter
            warnings.append(
                f"{method}: the detections span only {100 * got:.0f} % of the diameter (all candidates: "
                f"{100 * allowed:.0f} %); clustered keypoints condition PnP badly, consider fps or more views"
            )
    if len(idx) < n:
        top = farthest_point_sampling(pts, n - len(idx), 0, chosen=xyz if len(xyz) else None)
        warnings.append(
            f"{method}: only {len(idx)} usable detections at {spacing:.4g} m spacing over {views} views; "
            f"{n - len(idx)} point(s) added by fps"
        )
        xyz = np.vstack([xyz, pts[top]])
        normals = np.vstack([normals, pt_normals[top]])
        sources += ["fps"] * len(top)
    return xyz, normals, sources, warnings


def seed_keypoints(
    loaded,
    method: str,
    n: int,
    seed: int = 0,
    views: int = 24,
    min_spacing_m: float | None = None,
    renderer=None,
    n_samples: int = 20000,
) -> KeypointSet:
    """Seed N keypoints on a LoadedMesh with one of METHODS (module docstring)."""
    if method not in METHODS:
        raise SeedError(f"method must be one of {METHODS}, got {method!r}")
    if n < 1:
        raise SeedError("n must be at least 1")
    if views < 1:
        raise SeedError("views must be at least 1")
    mesh = loaded.mesh
    spacing = default_min_spacing(loaded.diameter) if min_spacing_m is None else float(min_spacing_m)
    if spacing <= 0:
        raise SeedError("min_spacing_m must be positive (it also rules out duplicates)")
    rng = np.random.default_rng(seed)
    vs = sample_views(mesh, views, rng)
    pts, faces = visible_samples(mesh, vs, n_samples, rng, loaded.diameter)
    if len(pts) == 0:
        raise SeedError("no surface point is visible from the sampled views")
    fnormals = np.asarray(mesh.face_normals, np.float64)
    warnings: list[str] = []
    xyz, normals, sources = np.zeros((0, 3)), np.zeros((0, 3)), []

    if method == "random":
        idx = greedy_spaced(pts, rng.permutation(len(pts)), n, spacing)
        xyz, normals, sources = pts[idx], fnormals[faces[idx]], ["random"] * len(idx)
    elif method == "fps":
        idx = farthest_point_sampling(pts, n, int(rng.integers(len(pts))))
        xyz, normals, sources = pts[idx], fnormals[faces[idx]], ["fps"] * len(idx)
    else:
        xyz, normals, sources, found = _detector_keypoints(
            loaded, method, n, vs, spacing, renderer, pts, fnormals[faces], views
        )
        warnings += found

    if len(xyz) < n:
        raise SeedError(
            f"{method}: only {len(xyz)} of {n} points fit at min spacing {spacing:.4g} m; lower min_spacing_m or n"
        )
    dmin = _min_pairwise(xyz)
    if dmin < spacing:
        raise SeedError(
            f"{method}: {n} points cannot be {spacing:.4g} m apart on this visible surface (closest pair "
            f"{dmin:.4g} m); lower min_spacing_m or n"
        )
    kps = [
        Keypoint(name=nm, xyz=p.tolist(), normal=q.tolist(), source=s)
        for nm, p, q, s in zip(_names(n), xyz, normals, sources)
    ]
    seeder = Seeder(method=method, seed=int(seed), n=int(n), views=int(views), min_spacing_m=float(spacing))
    mref = MeshRef(path=loaded.path, sha256=loaded.sha256, scale_to_m=loaded.scale_to_m)
    return KeypointSet(mesh=mref, keypoints=kps, seeder=seeder, warnings=warnings)


def _min_pairwise(x: np.ndarray) -> float:
    if len(x) < 2:
        return np.inf
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    d[np.diag_indices(len(x))] = np.inf
    return float(d.min())


def import_keypoints(loaded, xyz_m: np.ndarray, names: list[str] | None = None) -> KeypointSet:
    """An existing 3D list (metres, mesh frame) as a keypoint set, snapped to the closest surface point."""
    xyz_m = np.asarray(xyz_m, np.float64).reshape(-1, 3)
    if not len(xyz_m):
        raise SeedError("imported keypoint list is empty")
    closest, dist, tri = trimesh.proximity.closest_point(loaded.mesh, xyz_m)
    names = names or _names(len(xyz_m))
    if len(names) != len(xyz_m):
        raise SeedError("names and points differ in length")
    warnings = []
    if len(dist) and float(np.max(dist)) > 1e-9:
        warnings.append(f"imported points snapped to the surface by up to {float(np.max(dist)):.3g} m")
    fn = np.asarray(loaded.mesh.face_normals, np.float64)[np.asarray(tri)]
    kps = [
        Keypoint(name=nm, xyz=p.tolist(), normal=q.tolist(), source="imported")
        for nm, p, q in zip(names, closest, fn)
    ]
    mref = MeshRef(path=loaded.path, sha256=loaded.sha256, scale_to_m=loaded.scale_to_m)
    return KeypointSet(
        mesh=mref, keypoints=kps, seeder=Seeder(method="imported", n=len(kps)), warnings=warnings
    )


def read_kpts3d_json(path: str | Path, dataset: str, obj_id: int) -> np.ndarray:
    """The hand-annotated semantic keypoints file of Schmeckpeper et al. ({dataset: {obj_id: [[x,y,z] mm]}}) in m."""
    d = json.loads(Path(path).read_text())
    return np.asarray(d[dataset][str(obj_id)], np.float64) / MM_PER_M
