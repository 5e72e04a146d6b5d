"""Articulated robots from URDF: joints, limits, forward kinematics and link meshes.

yourdfpy parses the URDF (and trimesh, with pycollada for .dae, loads the meshes). Forward kinematics is keyloc's
own numpy chain over the parsed joints, because the kinematic prior differentiates it many times per frame and
yourdfpy's scene-graph update is slower; tests check it against yourdfpy and against an independent chain.

Frames: every transform here is T_base_link (4x4, metres), the base being the URDF's root link. Joint values are
radians (revolute, continuous) or metres (prismatic), ordered as `Robot.joint_names` (the actuated joints).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Joint values this far beyond a limit are accepted (encoder noise at a hard stop); further out is an error.
LIMIT_TOLERANCE = 0.01


@dataclass(frozen=True)
class Joint:
    name: str
    kind: str  # revolute | continuous | prismatic | fixed
    parent: str
    child: str
    origin: np.ndarray  # 4x4 T_parent_jointframe
    axis: np.ndarray  # unit 3-vector in the joint frame
    lower: float
    upper: float
    mimic: tuple[str, float, float] | None = None  # (joint, multiplier, offset)


@dataclass
class Robot:
    name: str
    urdf_path: Path
    base_link: str
    joints: list[Joint]  # in topological order (parents before children)
    joint_names: list[str]  # actuated joints, the order of q
    links: list[str]
    parent_of: dict[str, str | None]
    _urdf: object = field(repr=False, default=None)

    @property
    def lower(self) -> np.ndarray:
        return np.array([self.joint(n).lower for n in self.joint_names])

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.joint(n).upper for n in self.joint_names])

    def joint(self, name: str) -> Joint:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(name)

    def adjacent(self, a: str, b: str) -> bool:
        """Links joined by one joint (parent and child)."""
        return self.parent_of.get(a) == b or self.parent_of.get(b) == a

    def check_q(self, q, field: str = "joints") -> np.ndarray:
        """Validate a joint vector: length, finite, within limits (+/- LIMIT_TOLERANCE). Returns it clipped."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (len(self.joint_names),):
            raise ValueError(
                f"{field}: expected {len(self.joint_names)} values {self.joint_names}, got shape {q.shape}"
            )
        if not np.all(np.isfinite(q)):
            raise ValueError(f"{field}: must be finite")
        lo, hi = self.lower, self.upper
        bad = (q < lo - LIMIT_TOLERANCE) | (q > hi + LIMIT_TOLERANCE)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"{field}: {self.joint_names[i]} = {q[i]:.4f} is outside its limits [{lo[i]:.4f}, {hi[i]:.4f}]"
                f" by more than {LIMIT_TOLERANCE}"
            )
        return np.clip(q, lo, hi)

    def fk(self, q) -> dict[str, np.ndarray]:
        """Forward kinematics: {link: T_base_link (4x4)} for joint vector q (no limit check)."""
        q = np.asarray(q, dtype=np.float64)
        value = dict(zip(self.joint_names, q))
        T = {self.base_link: np.eye(4)}
        for j in self.joints:
            if j.mimic is not None:
                src, mult, off = j.mimic
                v = mult * value[src] + off
            else:
                v = value.get(j.name, 0.0)
            T[j.child] = T[j.parent] @ j.origin @ _joint_motion(j.kind, j.axis, v)
        return T

    def link_points(self, q, links: list[str], points: np.ndarray) -> np.ndarray:
        """Points given in their link's frame ([N,3], one link name each) -> base frame [N,3]."""
        T = self.fk(q)
        out = np.empty((len(links), 3))
        for i, (link, p) in enumerate(zip(links, points)):
            out[i] = T[link][:3, :3] @ p + T[link][:3, 3]
        return out

    def link_meshes(self, kind: str = "collision", max_faces: int | None = None) -> dict[str, list]:
        """{link: [(trimesh.Trimesh in metres, T_link_mesh 4x4), ...]} from the visual or collision geometry.

        The Panda's visual meshes total about 400k vertices; `collision` (or `max_faces`, a quadric decimation
        per mesh) keeps training renders fast.
        """
        import trimesh

        u = self._urdf
        out: dict[str, list] = {}
        for link in u.robot.links:
            geoms = link.collisions if kind == "collision" else link.visuals
            items = []
            for g in geoms:
                if g.geometry.mesh is None:
                    continue
                path = _resolve(g.geometry.mesh.filename, self.urdf_path)
                loaded = trimesh.load(path, force="mesh", process=False)
                if g.geometry.mesh.scale is not None:
                    loaded.apply_scale(np.asarray(g.geometry.mesh.scale, dtype=np.float64))
                if max_faces is not None and len(loaded.faces) > max_faces:
                    loaded = decimate(loaded, max_faces)
                origin = np.eye(4) if g.origin is None else np.asarray(g.origin, dtype=np.float64)
                items.append((loaded, origin))
            if items:
                out[link.name] = items
        return out


def decimate(mesh, max_faces: int):
    """At most max_faces triangles: quadric decimation where the `fast_simplification` package is installed,
    else vertex clustering (vertices snapped to a grid whose cell grows until the face count fits; faces that
    collapse are dropped). Vertex colours of the first vertex in each cell are kept."""
    import trimesh

    try:
        return mesh.simplify_quadric_decimation(face_count=max_faces)
    except Exception:  # fast_simplification is not installed here: cluster instead
        pass
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    colors = None
    if getattr(mesh.visual, "kind", None) == "vertex":
        colors = np.asarray(mesh.visual.vertex_colors)
    lo = v.min(axis=0)
    cell = float(np.linalg.norm(v.max(axis=0) - lo)) / np.sqrt(max_faces)
    for _ in range(60):
        keys = np.floor((v - lo) / cell).astype(np.int64)
        _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.ravel()
        nf = inverse[f]
        ok = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
        nf = np.unique(np.sort(nf[ok], axis=1), axis=0, return_index=True)[1]
        faces = inverse[f][ok][np.sort(nf)]
        if len(faces) <= max_faces:
            break
        cell *= 1.25
    # cell centroid of the merged vertices
    counts = np.bincount(inverse, minlength=len(first)).astype(np.float64)
    verts = np.stack([np.bincount(inverse, weights=v[:, i], minlength=len(first)) for i in range(3)], 1)
    verts /= counts[:, None]
    out = trimesh.Trimesh(verts, faces, process=False)
    if colors is not None:
        out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=colors[first])
    return out


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    C = 1 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def _joint_motion(kind: str, axis: np.ndarray, v: float) -> np.ndarray:
    M = np.eye(4)
    if kind in ("revolute", "continuous"):
        M[:3, :3] = _rotation(axis, v)
    elif kind == "prismatic":
        M[:3, 3] = axis * v
    return M


def _resolve(filename: str, urdf_path: Path) -> str:
    """package://pkg/rel -> the folder above urdf/ (the package root), or a path relative to the URDF."""
    m = re.match(r"package://[^/]+/(.*)", filename)
    if m:
        root = urdf_path.parent.parent if urdf_path.parent.name == "urdf" else urdf_path.parent
        return str(root / m.group(1))
    if filename.startswith("file://"):
        return filename[len("file://") :]
    p = Path(filename)
    return str(p if p.is_absolute() else urdf_path.parent / p)


def load_robot(path: str | Path) -> Robot:
    """Parse a URDF; mesh references (package://, relative or absolute) resolve next to the file."""
    import yourdfpy

    urdf_path = Path(path).resolve()
    if not urdf_path.exists():
        raise FileNotFoundError(f"URDF not found: {urdf_path}")
    u = yourdfpy.URDF.load(
        str(urdf_path),
        filename_handler=lambda f: _resolve(f, urdf_path),
        load_meshes=False,
        build_scene_graph=False,
    )
    parent_of: dict[str, str | None] = {link.name: None for link in u.robot.links}
    by_parent: dict[str, list] = {}
    for j in u.robot.joints:
        parent_of[j.child] = j.parent
        by_parent.setdefault(j.parent, []).append(j)
    roots = [n for n, p in parent_of.items() if p is None]
    if len(roots) != 1:
        raise ValueError(f"URDF {urdf_path.name}: expected one root link, found {roots}")
    ordered: list[Joint] = []
    stack = [roots[0]]
    while stack:  # depth-first from the root: parents before children
        link = stack.pop()
        for j in reversed(by_parent.get(link, [])):
            axis = np.asarray(j.axis if j.axis is not None else [1.0, 0, 0], dtype=np.float64)
            n = np.linalg.norm(axis)
            axis = axis / n if n > 0 else axis
            lo = j.limit.lower if j.limit is not None and j.limit.lower is not None else -np.inf
            hi = j.limit.upper if j.limit is not None and j.limit.upper is not None else np.inf
            if j.type == "continuous":
                lo, hi = -np.inf, np.inf
            mimic = None
            if j.mimic is not None:
                mimic = (j.mimic.joint, float(j.mimic.multiplier or 1.0), float(j.mimic.offset or 0.0))
            origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64)
            ordered.append(
                Joint(j.name, j.type, j.parent, j.child, origin, axis, float(lo), float(hi), mimic)
            )
            stack.append(j.child)
    actuated = [
        j.name for j in ordered if j.kind in ("revolute", "continuous", "prismatic") and j.mimic is None
    ]
    return Robot(
        name=u.robot.name,
        urdf_path=urdf_path,
        base_link=roots[0],
        joints=ordered,
        joint_names=actuated,
        links=[link.name for link in u.robot.links],
        parent_of=parent_of,
        _urdf=u,
    )
