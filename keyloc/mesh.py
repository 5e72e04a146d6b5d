"""Loading CAD meshes into metres: .obj (+.mtl and textures), .ply (vertex colours or a TextureFile), .glb/.gltf, .stl.

Units rule (`units="auto"`):
- glTF (.glb/.gltf) is metres by specification, so auto means metres.
- Every other format carries no unit. Auto then follows one rule: **a diameter above 10 (file units) means
  millimetres, otherwise metres** (no hand-held object is 10 m across, and few are under 10 mm). The choice is
  returned in `units_chosen` and a warning says that the file was unitless and what was chosen, so a user can
  pass `units="m"` or `units="mm"` to override it.

The mesh is never re-centred or re-oriented: vertices are the file's vertices times `scale_to_m`
(`process=False`, so vertex order and count are the file's too). Keypoint files store xyz in this frame.

The diameter is the exact maximum distance between two vertices. The farthest pair of a point set lies on its
convex hull, so the maximum is taken over the hull's vertices only (all pairs, in chunks).
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from keyloc.pixels import MM_PER_M

SUPPORTED_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl")
AUTO_MM_DIAMETER = 10.0  # file units; above this, a unitless file is taken to be in millimetres
# The diameters (metres) of the objects keyloc is for. Outside it the units are almost surely wrong (a mm file
# read as metres is 1000x too big); the commands refuse such a mesh unless --force, the service warns.
PLAUSIBLE_DIAMETER_M = (1e-3, 20.0)


class MeshLoadError(ValueError):
    """A mesh file that cannot be used: missing, unsupported, unreadable or without triangles."""


class MeshSizeError(MeshLoadError):
    """A mesh whose diameter lies outside PLAUSIBLE_DIAMETER_M (almost always: the wrong units)."""


def implausible_size(diameter_m: float, units: str) -> str | None:
    """Why a diameter (metres, read with `units` "m" or "mm") is not an object's, or None when it is plausible."""
    lo, hi = PLAUSIBLE_DIAMETER_M
    if lo <= diameter_m <= hi:
        return None
    other, as_other = ("mm", diameter_m / MM_PER_M) if units == "m" else ("m", diameter_m * MM_PER_M)
    return (
        f"diameter {diameter_m:.4g} m (read as {units}) is outside the plausible range 1 mm - 20 m for an object; "
        f"the units are probably wrong (read as {other} it would be {as_other:.4g} m)"
    )


def size_refusal(path: str | Path, diameter_m: float, units: str) -> str | None:
    """The commands' one-line refusal of an implausible size (what is wrong and what to pass), or None."""
    why = implausible_size(diameter_m, units)
    return None if why is None else f"{path}: {why}; pass the right --units, or --force if the size is real"


def check_plausible_size(lm: LoadedMesh, force: bool = False) -> None:
    """The commands' size rule: raise MeshSizeError (size_refusal's line) when the diameter is implausible,
    unless `force`."""
    refusal = size_refusal(lm.path, lm.diameter, lm.units_chosen)
    if refusal is not None and not force:
        raise MeshSizeError(refusal)


@dataclass
class LoadedMesh:
    mesh: trimesh.Trimesh  # in metres, in the file's own frame
    path: str
    sha256: str  # of the file bytes
    scale_to_m: float  # file units -> metres (1.0 or 0.001)
    units_chosen: str  # "m" or "mm"
    n_vertices: int
    n_faces: int
    bounds: np.ndarray  # (2, 3) metres, min and max corner
    diameter: float  # metres, exact max vertex distance
    warnings: list[str] = field(default_factory=list)
    textured: bool = False  # has UV coordinates and a texture image
    vertex_colored: bool = False

    def stats(self) -> dict:
        """Plain-JSON summary (the load_mesh op's result)."""
        return {
            "path": self.path,
            "sha256": self.sha256,
            "units": self.units_chosen,
            "scale_to_m": self.scale_to_m,
            "n_vertices": self.n_vertices,
            "n_faces": self.n_faces,
            "bounds": self.bounds.tolist(),
            "diameter": self.diameter,
            "textured": self.textured,
            "vertex_colored": self.vertex_colored,
            "warnings": list(self.warnings),
        }


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def exact_diameter(vertices: np.ndarray) -> float:
    """max_{i,j} ||v_i - v_j||, computed over the convex hull's vertices (where the farthest pair lies)."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.unique(np.asarray(vertices, dtype=np.float64), axis=0)
    if len(pts) < 2:
        return 0.0
    if len(pts) > 4:
        try:
            pts = pts[ConvexHull(pts).vertices]
        except QhullError:
            # Flat or degenerate point sets: joggled hull; its vertex indices still name input points exactly.
            try:
                pts = pts[ConvexHull(pts, qhull_options="QJ").vertices]
            except QhullError:
                pass
    best = 0.0
    chunk = max(1, 4_000_000 // len(pts))
    for i in range(0, len(pts), chunk):
        d2 = ((pts[i : i + chunk, None, :] - pts[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


def _as_single_mesh(loaded, path: Path) -> trimesh.Trimesh:
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise MeshLoadError(f"{path}: the file holds no triangle mesh")
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshLoadError(f"{path}: the file holds a {type(loaded).__name__}, not a triangle mesh")
    return loaded


def models_info_symmetry_warning(models_info: str | Path | dict, obj_id: int) -> str | None:
    """A warning when BOP models_info.json declares symmetries for obj_id (keypoints on it are ambiguous)."""
    info = models_info
    if not isinstance(info, dict):
        info = json.loads(Path(models_info).read_text())
    entry = info.get(str(obj_id)) or info.get(obj_id)  # type: ignore[call-overload]
    if not entry:
        return None
    kinds = []
    if entry.get("symmetries_discrete"):
        kinds.append(f"{len(entry['symmetries_discrete'])} discrete")
    if entry.get("symmetries_continuous"):
        kinds.append(f"{len(entry['symmetries_continuous'])} continuous")
    if not kinds:
        return None
    return (
        f"models_info.json declares {' and '.join(kinds)} symmetr{'ies' if len(kinds) > 1 else 'y'} for obj_id "
        f"{obj_id}: keypoints on a symmetric object are ambiguous (symmetric poses give the same image)"
    )


def load_mesh(path: str | Path, units: str = "auto") -> LoadedMesh:
    """Load a mesh file into metres. units: "auto" (rule in the module docstring), "m" or "mm"."""
    path = Path(path)
    if units not in ("auto", "m", "mm"):
        raise MeshLoadError(f"units must be 'auto', 'm' or 'mm', got {units!r}")
    if not path.is_file():
        raise MeshLoadError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshLoadError(
            f"{path}: unsupported mesh format {suffix!r} (supported: {', '.join(SUPPORTED_SUFFIXES)})"
        )
    try:
        loaded = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as e:  # trimesh raises many types for malformed files
        raise MeshLoadError(f"{path}: cannot parse as {suffix[1:]}: {type(e).__name__}: {e}") from None
    mesh = _as_single_mesh(loaded, path)
    if len(mesh.faces) == 0 or len(mesh.vertices) < 3:
        raise MeshLoadError(f"{path}: the mesh has no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise MeshLoadError(f"{path}: the mesh has non-finite vertex coordinates")

    warnings: list[str] = []
    diameter_file = exact_diameter(mesh.vertices)
    if units == "auto":
        if suffix in (".glb", ".gltf"):
            chosen = "m"
        else:
            chosen = "mm" if diameter_file > AUTO_MM_DIAMETER else "m"
            warnings.append(
                f"{path.name} carries no units; auto chose {chosen} because its diameter {diameter_file:.6g} is "
                f"{'above' if chosen == 'mm' else 'at most'} {AUTO_MM_DIAMETER:g} (pass units='m' or 'mm' to override)"
            )
    else:
        chosen = units
    scale = 0.001 if chosen == "mm" else 1.0
    if scale != 1.0:
        mesh.apply_scale(scale)
    diameter = diameter_file * scale
    if implausible_size(diameter, chosen) is not None:
        warnings.append(f"diameter {diameter:.6g} m is implausible for an object; check the units")

    visual = mesh.visual
    textured = bool(
        visual.kind == "texture"
        and getattr(visual, "uv", None) is not None
        and getattr(getattr(visual, "material", None), "image", None) is not None
    ) or bool(
        visual.kind == "texture"
        and getattr(getattr(visual, "material", None), "baseColorTexture", None) is not None
    )
    vertex_colored = visual.kind == "vertex"

    m = re.fullmatch(r"obj_(\d+)", path.stem)
    info_path = path.parent / "models_info.json"
    if m and info_path.is_file():
        try:
            w = models_info_symmetry_warning(info_path, int(m.group(1)))
        except (OSError, ValueError):
            w = None
        if w:
            warnings.append(w)

    return LoadedMesh(
        mesh=mesh,
        path=str(path),
        sha256=file_sha256(path),
        scale_to_m=scale,
        units_chosen=chosen,
        n_vertices=len(mesh.vertices),
        n_faces=len(mesh.faces),
        bounds=np.asarray(mesh.bounds, dtype=np.float64),
        diameter=diameter,
        warnings=warnings,
        textured=textured,
        vertex_colored=vertex_colored,
    )
