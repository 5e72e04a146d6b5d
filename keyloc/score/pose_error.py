"""Pose error functions, one metric per function (in the style of bop_toolkit_lib/pose_error.py).

Conventions (keyloc): a pose is T_cam_model = (R, t) with x_cam = R·x_model + t; R is a 3x3 rotation, t a
3-vector in metres; model points are [M, 3] float64 in metres in the model frame; K is the 3x3 pinhole matrix
(OpenCV: x right, y down, z forward; pixel (u, v) = (column, row), integer coordinates are pixel centres).
Lengths come back in metres, projections in pixels, angles in degrees (`re`; `re_rad` gives radians).
Symmetries are (R_syms [S,3,3], t_syms [S,3] metres), identity included (see symmetry.py).

The numbers match bop_toolkit (ADD, ADI, MSSD, MSPD, RE, TE, Proj, VSD) on LM-O to ~1e-9 relative; the test
tests/test_scoring_bop_reference.py checks every estimate in shared/data/bop_toolkit_vectors.
bop_toolkit's eval script skips some pairs (error = inf when the bounding spheres do not overlap, VSD = 1 when
their projections do not overlap); these functions always compute the value, recall.py applies the shortcuts.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from scipy.spatial import cKDTree

# Annotation shorthands: an array, and a symmetry set (R_syms [S,3,3], t_syms [S,3] metres).
Array = np.ndarray
Syms = tuple[np.ndarray, np.ndarray]

# Symmetry sets are processed in chunks so that S·M transformed points never exceed this many (memory bound).
_SYM_CHUNK_POINTS = 2_000_000


def transform_pts(pts: Array, R: Array, t: Array) -> Array:
    """x_cam = R·x + t for every row of pts [M,3]."""
    return pts @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(1, 3)


def project_pts(pts: Array, K: Array, R: Array, t: Array) -> Array:
    """Pixels [M,2] of model points: (u, v, 1)·z = K·(R·x + t)."""
    P = np.asarray(K, np.float64) @ np.hstack(
        [np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3, 1)]
    )
    x = pts @ P[:, :3].T + P[:, 3]
    return x[:, :2] / x[:, 2:3]


def add(R_e: Array, t_e: Array, R_g: Array, t_g: Array, pts: Array) -> float:
    """ADD (Hinterstoisser et al., ACCV'12): mean over model points x of ‖(R_e·x + t_e) − (R_g·x + t_g)‖ [m]."""
    d = transform_pts(pts, R_e, t_e) - transform_pts(pts, R_g, t_g)
    return float(np.linalg.norm(d, axis=1).mean())


def adi(R_e: Array, t_e: Array, R_g: Array, t_g: Array, pts: Array) -> float:
    """ADI / ADD-S (Hinterstoisser et al.): mean over GT-posed points of the distance to the nearest
    estimate-posed point, e = mean_{x∈M} min_{y∈M} ‖(R_g·x + t_g) − (R_e·y + t_e)‖ [m].

    It needs no symmetry list: it is closest-point by construction (and so also forgives non-symmetric errors
    such as sliding along a flat face).
    """
    # An unbalanced tree with bigger leaves builds ~2x faster; the nearest neighbours are exact either way.
    tree = cKDTree(transform_pts(pts, R_e, t_e), leafsize=32, balanced_tree=False)
    dists, _ = tree.query(transform_pts(pts, R_g, t_g), k=1)
    return float(dists.mean())


def ad(R_e: Array, t_e: Array, R_g: Array, t_g: Array, pts: Array, symmetric: bool) -> float:
    """BOP's "ad" error: ADI for symmetric objects (models_info lists symmetries), ADD otherwise [m]."""
    return adi(R_e, t_e, R_g, t_g, pts) if symmetric else add(R_e, t_e, R_g, t_g, pts)


def bop_correct(error_m: float, diameter_m: float, k: float = 0.1) -> bool:
    """BOP / LINEMOD correctness of an ADD, ADI or "ad" error: e < k·diameter (k = 0.1 by default)."""
    return bool(error_m < k * diameter_m)


def re_rad(R_e: Array, R_g: Array) -> float:
    """Rotation error in radians: arccos((tr(R_e·R_g⁻¹) − 1) / 2), the argument clipped to [−1, 1].

    For a rotation R_g⁻¹ = R_gᵀ; like bop_toolkit we use the inverse, which keeps the digits identical for the
    slightly non-orthonormal matrices of text files. Note: the thesis prints this formula wrongly; this is the
    standard angle of the relative rotation R_e·R_gᵀ (Hodaň et al. 2016).
    Why the inverse matters: LM-O's GT rotations are orthonormal only to ~2e-3, and with R_gᵀ instead of R_g⁻¹
    the RE of MegaPose's LM-O estimates moves by up to 8.3° against bop_toolkit (small angles, where arccos is
    steep); with R_g⁻¹ it matches to 5e-7°.
    """
    R_e = np.asarray(R_e, np.float64)
    R_g = np.asarray(R_g, np.float64)
    c = float(0.5 * (np.trace(R_e @ np.linalg.inv(R_g)) - 1.0))
    return math.acos(min(1.0, max(-1.0, c)))


def re(R_e: Array, R_g: Array) -> float:
    """Rotation error RE in degrees: (180/π)·arccos((tr(R_e·R_gᵀ) − 1) / 2), argument clipped to [−1, 1].

    The thesis misprints this formula; keyloc (and bop_toolkit) use this one. See `re_rad`.
    """
    return math.degrees(re_rad(R_e, R_g))


def te(t_e: Array, t_g: Array) -> float:
    """Translation error TE = ‖t_e − t_g‖ [m]."""
    return float(
        np.linalg.norm(np.asarray(t_g, np.float64).reshape(3) - np.asarray(t_e, np.float64).reshape(3))
    )


def proj(R_e: Array, t_e: Array, R_g: Array, t_g: Array, K: Array, pts: Array) -> float:
    """2D projection error (Brachmann et al., CVPR'16): mean over model points of
    ‖π(K, R_e·x + t_e) − π(K, R_g·x + t_g)‖ [px]."""
    return float(np.linalg.norm(project_pts(pts, K, R_e, t_e) - project_pts(pts, K, R_g, t_g), axis=1).mean())


def _sym_chunks(n_sym: int, n_pts: int):
    step = max(1, _SYM_CHUNK_POINTS // max(1, n_pts))
    for a in range(0, n_sym, step):
        yield slice(a, min(n_sym, a + step))


def _gt_sym_poses(R_g: Array, t_g: Array, syms: Syms):
    """(R_g·R_s, R_g·t_s + t_g) for every symmetry s."""
    R_syms, t_syms = syms
    R_g = np.asarray(R_g, np.float64)
    t_g = np.asarray(t_g, np.float64).reshape(3)
    return R_g[None] @ R_syms, t_syms @ R_g.T + t_g


def _sym_point_dists(
    R_e: Array, t_e: Array, R_g: Array, t_g: Array, pts: Array, syms: Syms, reduce: str
) -> Array:
    """Per symmetry s: reduce_x ‖(R_e·x + t_e) − (R_g·R_s·x + R_g·t_s + t_g)‖, reduce = max or mean."""
    pe = transform_pts(pts, R_e, t_e)
    Rs, ts = _gt_sym_poses(R_g, t_g, syms)
    out = np.empty(len(Rs))
    for sl in _sym_chunks(len(Rs), len(pts)):
        pg = np.einsum("sij,mj->smi", Rs[sl], pts) + ts[sl, None, :]
        d = np.linalg.norm(pe[None] - pg, axis=2)
        out[sl] = d.max(axis=1) if reduce == "max" else d.mean(axis=1)
    return out


def mssd(R_e: Array, t_e: Array, R_g: Array, t_g: Array, pts: Array, syms: Syms) -> float:
    """MSSD (BOP'19): min over symmetries S of max over model points of
    ‖(R_e·x + t_e) − (R_g·R_s·x + R_g·t_s + t_g)‖ [m]."""
    return float(_sym_point_dists(R_e, t_e, R_g, t_g, pts, syms, "max").min())


def mspd(R_e: Array, t_e: Array, R_g: Array, t_g: Array, K: Array, pts: Array, syms: Syms) -> float:
    """MSPD (BOP'19): min over symmetries S of max over model points of
    ‖π(K, R_e·x + t_e) − π(K, R_g·R_s·x + R_g·t_s + t_g)‖ [px]."""
    pe = project_pts(pts, K, R_e, t_e)
    Rs, ts = _gt_sym_poses(R_g, t_g, syms)
    K = np.asarray(K, np.float64)
    best = math.inf
    for sl in _sym_chunks(len(Rs), len(pts)):
        x = np.einsum("sij,mj->smi", K[None] @ Rs[sl], pts) + (ts[sl] @ K.T)[:, None, :]
        uv = x[..., :2] / x[..., 2:3]
        best = min(best, float(np.linalg.norm(uv - pe[None], axis=2).max(axis=1).min()))
    return best


def acpd(R_e: Array, t_e: Array, R_g: Array, t_g: Array, pts: Array, syms: Syms) -> float:
    """ACPD (Hodaň et al., ECCVW'16, "average corresponding point distance"): ADD minimised over the
    symmetric GT poses, min_s mean_x ‖(R_e·x + t_e) − (R_g·R_s·x + R_g·t_s + t_g)‖ [m].
    With the identity as the only symmetry it equals ADD."""
    return float(_sym_point_dists(R_e, t_e, R_g, t_g, pts, syms, "mean").min())


def mcpd(R_e: Array, t_e: Array, R_g: Array, t_g: Array, pts: Array, syms: Syms) -> float:
    """MCPD (Hodaň et al., ECCVW'16, "maximum corresponding point distance"): min_s max_x of the same
    distances as ACPD [m]. It is the same quantity as BOP's MSSD (this function is MSSD under the thesis's name).
    """
    return mssd(R_e, t_e, R_g, t_g, pts, syms)


# --- silhouettes (IoU) ------------------------------------------------------------------------------------


def _signed_volume(vertices: Array, faces: Array) -> float:
    v0, v1, v2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return float(np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() / 6.0)


def silhouette_polygon(
    vertices: Array,
    faces: Array,
    K: Array,
    R: Array,
    t: Array,
    min_z: float = 1e-6,
    method: str = "arrangement",
):
    """The projected silhouette of a posed triangle mesh as a shapely (Multi)Polygon in pixel coordinates.

    It is the union of the projections of the front-facing triangles (normal towards the camera centre). For a
    closed mesh every silhouette point lies on a front-facing triangle, so this equals the union of all
    triangles at half the cost. The face winding is taken as outward when the signed volume is positive, else
    inward. Triangles with a vertex at z < min_z (at or behind the camera) are left out.

    method "union": shapely.union_all of the triangles. method "arrangement" (default, same polygon, 3-6x
    faster): front-facing triangles all keep their orientation in the image, so two that share an edge lie on
    either side of it and coverage can only change across the edges used by one front-facing triangle. Those
    edges are noded and polygonised; the faces of that arrangement whose interior point lies in a triangle are
    merged. Any GEOS failure falls back to "union".
    """
    faces = np.asarray(faces, dtype=np.int64)
    vc = transform_pts(np.asarray(vertices, np.float64), R, t)
    v0, v1, v2 = vc[faces[:, 0]], vc[faces[:, 1]], vc[faces[:, 2]]
    n = np.cross(v1 - v0, v2 - v0)
    facing = np.einsum("ij,ij->i", n, v0)
    outward = _signed_volume(np.asarray(vertices, np.float64), faces) >= 0.0
    front = facing < 0.0 if outward else facing > 0.0
    in_front = (v0[:, 2] > min_z) & (v1[:, 2] > min_z) & (v2[:, 2] > min_z)
    sel = faces[front & in_front]
    if len(sel) == 0:
        return shapely.Polygon()
    x = vc @ np.asarray(K, np.float64).T
    uv = x[:, :2] / np.where(np.abs(x[:, 2:3]) > 0, x[:, 2:3], np.inf)
    tri = uv[sel]  # [F, 3, 2]
    area2 = (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1]) - (tri[:, 2, 0] - tri[:, 0, 0]) * (
        tri[:, 1, 1] - tri[:, 0, 1]
    )
    tri = tri[np.abs(area2) > 1e-12]
    if len(tri) == 0:
        return shapely.Polygon()
    polys = shapely.polygons(np.concatenate([tri, tri[:, :1]], axis=1))
    if method == "arrangement":
        try:
            return _silhouette_by_arrangement(uv, sel, polys)
        except shapely.errors.GEOSException:
            pass
    elif method != "union":
        raise ValueError(f"method must be 'arrangement' or 'union', got {method!r}")
    return shapely.union_all(polys)


def _silhouette_by_arrangement(uv: Array, front_faces: Array, triangles: Array):
    edges = np.sort(
        np.concatenate([front_faces[:, [0, 1]], front_faces[:, [1, 2]], front_faces[:, [2, 0]]]), axis=1
    )
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = uniq[counts == 1]
    noded = shapely.union_all(shapely.linestrings(uv[boundary]))
    cells = shapely.get_parts(shapely.polygonize(shapely.get_parts(noded)))
    if len(cells) == 0:
        raise shapely.errors.GEOSException("no cells")
    hit = shapely.STRtree(triangles).query(shapely.point_on_surface(cells), predicate="intersects")
    keep = np.unique(hit[0])
    if len(keep) == 0:
        raise shapely.errors.GEOSException("no covered cell")
    return shapely.coverage_union_all(cells[keep])


def iou_silhouette(
    R_e: Array, t_e: Array, R_g: Array, t_g: Array, K: Array, vertices: Array, faces: Array
) -> float:
    """IoU of the projected silhouettes, area(S_e ∩ S_g) / area(S_e ∪ S_g), exact polygon areas in px²
    (shapely, front-facing triangles of the mesh; see `silhouette_polygon`). 0 when both are empty."""
    return iou_polygons(
        silhouette_polygon(vertices, faces, K, R_e, t_e), silhouette_polygon(vertices, faces, K, R_g, t_g)
    )


def iou_polygons(a, b) -> float:
    """IoU of two shapely geometries: area(a ∩ b) / area(a ∪ b); 0 when the union is empty."""
    union = a.union(b).area
    return float(a.intersection(b).area / union) if union > 0 else 0.0


# --- depth rendering (ray casting) and VSD ----------------------------------------------------------------


def render_depth(
    vertices: Array, faces: Array, K: Array, R: Array, t: Array, width: int, height: int
) -> Array:
    """Depth image [height, width] float64 (z in metres, 0 where the model is not seen) of the posed mesh.

    One ray per pixel centre (u, v) = (col, row) through K⁻¹·(u, v, 1), first hit (Embree through trimesh
    when available). Only pixels inside the projected bounding box of the vertices are cast.
    """
    import trimesh

    vc = transform_pts(np.asarray(vertices, np.float64), R, t)
    depth = np.zeros((height, width), np.float64)
    if not np.any(vc[:, 2] > 0):
        return depth
    K = np.asarray(K, np.float64)
    if np.all(vc[:, 2] > 1e-9):
        uv = (vc @ K.T)[:, :2] / (vc[:, 2:3])
        u0 = max(0, int(math.floor(uv[:, 0].min())) - 1)
        u1 = min(width - 1, int(math.ceil(uv[:, 0].max())) + 1)
        v0 = max(0, int(math.floor(uv[:, 1].min())) - 1)
        v1 = min(height - 1, int(math.ceil(uv[:, 1].max())) + 1)
    else:
        u0, u1, v0, v1 = 0, width - 1, 0, height - 1
    if u1 < u0 or v1 < v0:
        return depth
    us, vs = np.meshgrid(np.arange(u0, u1 + 1, dtype=np.float64), np.arange(v0, v1 + 1, dtype=np.float64))
    pix = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)], axis=1)
    dirs = pix @ np.linalg.inv(K).T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    mesh = trimesh.Trimesh(vertices=vc, faces=np.asarray(faces, np.int64), process=False)
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    except ImportError:  # pragma: no cover - embreex is a declared dependency
        from trimesh.ray.ray_triangle import RayMeshIntersector
    locs, index_ray, _ = RayMeshIntersector(mesh).intersects_location(
        np.zeros_like(dirs), dirs, multiple_hits=False
    )
    flat = np.zeros(us.size)
    flat[index_ray] = locs[:, 2]
    depth[v0 : v1 + 1, u0 : u1 + 1] = flat.reshape(us.shape)
    return depth


def depth_to_dist(depth: Array, K: Array) -> Array:
    """Distance image: ‖X‖ of the 3D point seen at each pixel centre, from the depth z (0 stays 0).
    dist = z·sqrt(((u − cx)/fx)² + ((v − cy)/fy)² + 1)."""
    h, w = depth.shape
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    px = (xs - K[0, 2]) / np.float64(K[0, 0])
    py = (ys - K[1, 2]) / np.float64(K[1, 1])
    d = depth.astype(np.float64)
    return np.sqrt((px * d) ** 2 + (py * d) ** 2 + d**2)


def vsd_from_depth(
    depth_test: Array,
    depth_est: Array,
    depth_gt: Array,
    K: Array,
    delta: float,
    taus,
    normalized_by_diameter: bool = True,
    diameter: float = 1.0,
    cost_type: str = "step",
) -> list[float]:
    """VSD (Hodaň, Michel et al., ECCV'18) from the test depth and the rendered depths (same units, e.g. m).

    Distance images D_test, D_e, D_g (depth_to_dist). Visibility masks in BOP'19 mode (missing test depth
    counts as visible): V_g = (D_g > 0) ∧ (D_g − D_test ≤ δ ∨ D_test = 0); V_e likewise for D_e, united with
    V_g ∧ (D_e > 0). With U = V_e ∪ V_g and I = V_e ∩ V_g, per τ:
        e_τ = (Σ_{p∈I} c(p) + |U \\ I|) / |U|,   c(p) = [|D_g(p) − D_e(p)| / d ≥ τ] (step) or min(1, ·/τ)
    where d = diameter when normalized_by_diameter, else 1. e_τ = 1 when U is empty.
    """
    d_test = depth_to_dist(depth_test, K)
    d_gt = depth_to_dist(depth_gt, K)
    d_est = depth_to_dist(depth_est, K)

    def visib(d_model):
        diff = d_model.astype(np.float32) - d_test.astype(np.float32)
        return np.logical_and(np.logical_or(diff <= delta, d_test == 0), d_model > 0)

    visib_gt = visib(d_gt)
    visib_est = np.logical_or(visib(d_est), np.logical_and(visib_gt, d_est > 0))
    inter = np.logical_and(visib_gt, visib_est)
    union_count = int(np.logical_or(visib_gt, visib_est).sum())
    comp_count = union_count - int(inter.sum())
    dists = np.abs(d_gt[inter] - d_est[inter])
    if normalized_by_diameter:
        dists = dists / diameter
    if union_count == 0:
        return [1.0] * len(taus)
    errors = []
    for tau in taus:
        if cost_type == "step":
            costs = dists >= tau
        elif cost_type == "tlinear":
            costs = np.minimum(dists / tau, 1.0)
        else:
            raise ValueError(f"unknown VSD cost type {cost_type!r}")
        errors.append(float((np.sum(costs) + comp_count) / float(union_count)))
    return errors


def vsd(
    R_e: Array,
    t_e: Array,
    R_g: Array,
    t_g: Array,
    depth_test: Array,
    K: Array,
    delta: float,
    taus,
    normalized_by_diameter: bool,
    diameter: float,
    vertices: Array,
    faces: Array,
    cost_type: str = "step",
) -> list[float]:
    """VSD of an estimate against the GT in a test depth image (metres; BOP'19: δ = 0.015 m, τ = 0.05..0.5·d).

    The model is rendered at both poses with `render_depth` (pixel-centre ray casting) and scored by
    `vsd_from_depth`. Differences to bop_toolkit come only from the renderer (OpenGL rasterisation there).
    """
    h, w = depth_test.shape
    depth_e = render_depth(vertices, faces, K, R_e, t_e, w, h)
    depth_g = render_depth(vertices, faces, K, R_g, t_g, w, h)
    return vsd_from_depth(
        depth_test, depth_e, depth_g, K, delta, taus, normalized_by_diameter, diameter, cost_type
    )


def model_diameter(pts: Array) -> float:
    """Largest distance between two model points (BOP's `diameter`), computed on the convex hull."""
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    pts = np.asarray(pts, np.float64)
    if len(pts) < 2:
        return 0.0
    try:
        hull = pts[ConvexHull(pts).vertices]
    except Exception:  # degenerate (planar/collinear) point sets have no 3-D hull
        hull = pts
    return float(pdist(hull).max())
