"""Loading CAD meshes into metres: .obj (+.mtl and textures), .ply (vertex colours or a TextureFile), .glb/.gltf, .stl.

Units: `units` is "m", "cm", "mm" (file units; `scale_to_m` 1.0, 0.01, 0.001) or "auto". The auto rule, in order:
1. glTF (.glb/.gltf) is metres by specification.
2. An .obj whose header comments name one unit (`obj_header_units`): the comment lines (`#`) before the file's
   first other line, within its first 64 KiB. A line names a unit when the word "unit"/"units" is followed by
   m, cm, mm or the unit's name (`# units: cm`, `# Units = centimeters`, `# units in mm`), or when it spells a
   unit's name out (`# all lengths in centimetres`; metre/meter, centimetre/centimeter, millimetre/millimeter,
   singular or plural, as whole words). An abbreviation alone (`# a 20 cm box`) is no hint, and a header that
   names two different units (`# converted from millimeters to centimeters`) gives none.
3. Otherwise the file carries no unit, and **a diameter above 10 (file units) means millimetres, otherwise
   metres** (no hand-held object is 10 m across, and few are under 10 mm); centimetres are never guessed.
The choice is returned in `units_chosen`, and a warning says how auto chose (header comment or diameter), so a
user can pass `--units m`, `cm` or `mm` to override it.

The mesh is never re-centred or re-oriented: vertices are the file's vertices times `scale_to_m`
(`process=False`, so vertex order and count are the file's too). Keypoint files store xyz in this frame, in
metres, with the `scale_to_m` the mesh was loaded with.

The diameter is the exact maximum distance between two vertices. The farthest pair of a point set lies on its
convex hull, so the maximum is taken over the hull's vertices only (all pairs, in chunks).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from keyloc.pixels import MM_PER_M

SUPPORTED_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl")
AUTO_MM_DIAMETER = 10.0  # file units; above this, a unitless file is taken to be in millimetres
# The units every command's --units takes (clients/args.py add_units lists the same) and their scale to metres.
UNITS = ("auto", "m", "cm", "mm")
SCALE_TO_M = {"m": 1.0, "cm": 0.01, "mm": 1.0 / MM_PER_M}
OBJ_HEADER_BYTES = 1 << 16  # how much of an .obj is searched for header comments
# The diameters (metres) of the objects keyloc is for. Outside it the units are almost surely wrong (a mm file
# read as metres is 1000x too big); the commands refuse such a mesh unless --force, the service warns.
PLAUSIBLE_DIAMETER_M = (1e-3, 20.0)


class MeshLoadError(ValueError):
    """A mesh file that cannot be used: missing, unsupported, unreadable or without triangles."""


class MeshSizeError(MeshLoadError):
    """A mesh whose diameter lies outside PLAUSIBLE_DIAMETER_M (almost always: the wrong units)."""


def units_of_scale(scale_to_m: float) -> str | None:
    """The unit ("m", "cm" or "mm") whose scale to metres is `scale_to_m` (a keypoint file's `mesh.scale_to_m`),
    or None for any other scale."""
    for u, s in SCALE_TO_M.items():
        if math.isclose(float(scale_to_m), s, rel_tol=1e-9):
            return u
    return None


def implausible_size(diameter_m: float, units: str) -> str | None:
    """Why a diameter (metres, read with `units` "m", "cm" or "mm") is not an object's, or None when it is
    plausible. The reason names the likelier unit: mm for a mesh read as m, m for one read as mm; for one read
    as cm, mm when it is too big and m when it is too small."""
    lo, hi = PLAUSIBLE_DIAMETER_M
    if lo <= diameter_m <= hi:
        return None
    other = {"m": "mm", "mm": "m"}.get(units) or ("mm" if diameter_m > hi else "m")
    as_other = diameter_m / SCALE_TO_M.get(units, 1.0) * SCALE_TO_M[other]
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
    scale_to_m: float  # file units -> metres (SCALE_TO_M: 1.0, 0.01 or 0.001)
    units_chosen: str  # "m", "cm" or "mm"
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


_UNIT_NAMES = {
    "m": ("m", "meter", "meters", "metre", "metres"),
    "cm": ("cm", "centimeter", "centimeters", "centimetre", "centimetres"),
    "mm": ("mm", "millimeter", "millimeters", "millimetre", "millimetres"),
}
_UNIT_OF_WORD = {w: u for u, words in _UNIT_NAMES.items() for w in words}
# "units: cm", "unit = mm", "units in centimeters", "UNITS m": the word after "unit(s)" names the unit
_AFTER_UNITS = re.compile(r"\bunits?\b\s*(?:[:=]\s*|(?:in|are|is)\s+)?([a-z]+)\b")
# a unit's name spelled out, as a whole word (abbreviations alone are no hint: "a 20 cm box")
_SPELLED = re.compile(r"\b((?:centi|milli)?met(?:er|re)s?)\b")


def _clip(line: str, n: int = 80) -> str:
    return line if len(line) <= n else line[: n - 3] + "..."


def obj_header_units(path: str | Path) -> tuple[str | None, list[str]]:
    """The unit an .obj's header comments name (the module docstring's rule 2): (unit or None, the comment lines
    that name a unit). None with lines: the header names more than one unit."""
    with open(path, "rb") as f:
        head = f.read(OBJ_HEADER_BYTES).decode("utf-8", errors="replace")
    found: dict[str, None] = {}
    lines: list[str] = []
    for raw in head.splitlines():
        line = raw.strip()
        if not line:
            continue
        if not line.startswith("#"):
            break
        text = line.lstrip("#").lower()
        named = [_UNIT_OF_WORD[w] for w in _AFTER_UNITS.findall(text) if w in _UNIT_OF_WORD]
        named += [_UNIT_OF_WORD[w] for w in _SPELLED.findall(text)]
        if named:
            lines.append(line)
            found.update(dict.fromkeys(named))
    return (next(iter(found)) if len(found) == 1 else None), lines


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
    """Load a mesh file into metres. units: "auto" (rule in the module docstring), "m", "cm" or "mm"."""
    path = Path(path)
    if units not in UNITS:
        raise MeshLoadError(f"units must be 'auto', 'm', 'cm' or 'mm', got {units!r}")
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
        override = "(pass --units m, cm or mm to override)"
        hinted, hint_lines = obj_header_units(path) if suffix == ".obj" else (None, [])
        if suffix in (".glb", ".gltf"):
            chosen = "m"
        elif hinted is not None:
            chosen = hinted
            warnings.append(
                f"{path.name}: auto chose {chosen} from its header comment {_clip(hint_lines[0])!r} {override}"
            )
        else:
            chosen = "mm" if diameter_file > AUTO_MM_DIAMETER else "m"
            why = (
                f"{path.name}: its header comments name more than one unit, so none is used "
                f"({' / '.join(_clip(ln) for ln in hint_lines[:3])})"
                if hint_lines
                else f"{path.name} carries no units"
            )
            warnings.append(
                f"{why}; auto chose {chosen} because its diameter {diameter_file:.6g} is "
                f"{'above' if chosen == 'mm' else 'at most'} {AUTO_MM_DIAMETER:g} {override}"
            )
    else:
        chosen = units
    scale = SCALE_TO_M[chosen]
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
