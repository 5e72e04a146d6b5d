"""Object symmetries for any mesh: declare them, check them against the mesh, detect them, and make keypoint
labels canonical (one label per image) so that training targets of a symmetric object never contradict.

A symmetry (R_s, t_s) maps the model onto itself, x -> R_s x + t_s; the posed model (R R_s, R t_s + t) then looks
exactly like (R, t) (keyloc/convert/symmetry.py uses the same convention for scoring).

Declaration (keyloc's own, metres): the two fields of a BOP models_info.json entry, lengths in metres:

    {"units": "m",
     "symmetries_discrete": [[r11, r12, r13, tx, r21, r22, r23, ty, r31, r32, r33, tz, 0, 0, 0, 1], ...],
     "symmetries_continuous": [{"axis": [x, y, z], "offset": [x, y, z]}],
     "source": "...", "check": {...}}

`symmetries_discrete` are 4x4 row-major transforms (t in m); `symmetries_continuous` a rotation by any angle about
`axis` through the point `offset` (m). On reading, the discrete set is closed into its group (every product of
declared elements is listed, as bop_toolkit expects: it does not compose them; a product within 5 deg of a listed
element counts as it, since BOP's fitted rotations are not exact turns), rotations are re-orthonormalised
(BOP files store 6 digits) and mirror transforms (det -1) are refused: no pose reproduces a mirror image.
`source` and `check` are informational. A declaration file is a sidecar `{"format": "keyloc.symmetries",
"version": 1, "mesh": {"sha256", "scale_to_m"}, ...the fields above}`; `load_declaration` also reads the same
fields under a keypoint-set file's optional `symmetries` key (docs/formats.md) and a BOP models_info.json (mm,
converted to metres here), as inputs of `keyloc symmetry check`.

Check (`check_symmetries`): area-uniform surface samples (2,000, seed 0) are moved by each group element (and by
each continuous axis at 5 angles) and their exact distance to the surface is measured (trimesh closest point). An
element maps the mesh onto itself when the mean distance is at most `tolerance` (1.25 % of the diameter) and the
95th percentile at most 2.4 x that. Measured (mean / 95th percentile, % of the diameter): LM-O eggbox's and glue's
own declarations give 0.77 / 1.96 and 0.67 / 1.89; the same turns made 10 deg larger 1.83 / 4.99 and 1.09 / 3.83
(rejected); eggbox's half turns about x and y 2.4 / 7.3; the bundled asymmetric object's best candidate more than
2 (tests/test_default_object.py).

Detection (`detect_symmetries`): candidate axes are the mesh frame's x, y, z and the principal axes of the surface
(exact area moments), all through the surface centroid; per axis a continuous symmetry (3 unrelated angles) and
n-fold rotations (n = 12 .. 2, the largest that passes), screened on a k-d tree of dense samples, then checked
exactly as above. Nothing is declared until a person accepts it (`keyloc symmetry detect MESH --accept`, or
the question it asks on a terminal; clients/cmd_symmetry.py).

Where a declaration is read (WHERE_READ; `keyloc symmetry --help` and docs/guide/generate.md say the same, and
tests/test_symmetry_guard.py checks it): training follows `find_declaration`, the sidecar next to the mesh
(`sidecar_path`: part.ply -> part.symmetries.json), or a declaration in the render_pool request
(scene_server/ops_control.py symmetries_arg); nothing else.

Canonical labels (`canonical_pose`): the equivalent poses of (R, t) are {(R R_s, R t_s + t)} over the group; the
canonical one has the rotation closest to a reference (the identity, i.e. the model frame aligned with the camera:
the largest trace of R_ref^T R R_s; for a continuous axis the best angle in closed form). It depends only on the
set, so two poses that give the same image give the same labels. The view pool (keyloc.control.pool,
ViewRenderer(symmetries=...)) projects and ray casts the keypoints with it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from keyloc.convert.symmetry import rotation_about_axis

FORMAT = "keyloc.symmetries"
VERSION = 1
DEFAULT_TOLERANCE = 0.0125  # mean surface distance / diameter (module doc: measured margins)
P95_FACTOR = 2.4  # the 95th percentile may be this much larger than the mean tolerance
CHECK_SAMPLES = 2000
CONTINUOUS_CHECK_ANGLES = (0.7, 1.9, 2.9, 3.9, 5.3)  # radians, no two related by a small fraction of 2 pi
CONTINUOUS_DETECT_ANGLES = (0.9, 2.3, 4.1)
MAX_ORDER = 12
MAX_GROUP = 256  # a discrete set that does not close within this is not a finite rotation group
SAME_ROTATION_RAD = math.radians(1.0)  # candidate axes closer than this are one axis
# Closing a declared set into its group: a product within this of a listed element (or of the identity) is that
# element. BOP's rotations are fitted to scans: LM-O glue's half turn is 178.5 deg, its square a 3 deg turn, which
# an exact closure would chain into 235 elements. Rotation groups up to C36 (10 deg apart) stay distinct.
CLOSE_RAD = math.radians(5.0)


# Where keyloc reads symmetries, said once: `keyloc symmetry --help` (clients/cmd_symmetry.py) and
# docs/guide/generate.md carry this text word for word (tests/test_symmetry_guard.py).
WHERE_READ = (
    "Where symmetries are read: training views (the render_pool op, so keyloc pool, keyloc train --pool and "
    "the demo, and the view feeder of keyloc stream) follow the sidecar next to the mesh (part.ply -> "
    "part.symmetries.json), read where the scene service loads the mesh; a `symmetries` declaration in a "
    "render_pool request replaces it. Nothing else is read for training: a keypoint-set file's `symmetries` "
    "field and a BOP models_info.json are inputs of `keyloc symmetry check` only (with --accept it writes "
    "them as the sidecar), and keyloc generate (full frames) reads no declaration. Scoring (keyloc evaluate, "
    "keyloc score) takes symmetries from the dataset's models_info.json."
)


class SymmetryError(ValueError):
    """A symmetry declaration that is malformed or does not map its mesh onto itself (one line)."""


# ------------------------------------------------------------------------------------------------ geometry


def rotation_angle(R: np.ndarray) -> float:
    return float(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))))


def axis_angle(R: np.ndarray) -> tuple[np.ndarray, float]:
    """(unit axis, angle in [0, pi]) of a rotation; the axis of the identity is z."""
    ang = rotation_angle(R)
    if ang < 1e-9:
        return np.array([0.0, 0.0, 1.0]), 0.0
    if math.pi - ang < 1e-6:  # a half turn: the axis is the eigenvector of eigenvalue +1
        w, v = np.linalg.eigh((R + R.T) / 2.0)
        a = v[:, int(np.argmax(w))]
    else:
        a = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    a = a / np.linalg.norm(a)
    k = int(np.argmax(np.abs(a)))
    return (a if a[k] > 0 else -a), ang


def _orthonormal(R: np.ndarray, where: str) -> np.ndarray:
    R = np.asarray(R, np.float64)
    if np.linalg.det(R) < 0:
        raise SymmetryError(f"{where}: a mirror transform (det < 0); a pose never shows a mirror image")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-2:
        raise SymmetryError(f"{where}: the 3x3 part is not a rotation (|R^T R - I| = {err:.3g})")
    if err <= 1e-12:  # exact (e.g. signed permutations): keep the bits, so products stay exact
        return R
    u, _, vt = np.linalg.svd(R)
    return u @ vt


# ------------------------------------------------------------------------------------------------ declaration


@dataclass
class Symmetries:
    """A checked-structure declaration in metres: `discrete` the non-identity elements of the closed group
    (R [3, 3], t [3]), `continuous` the axes (unit axis, offset point)."""

    discrete: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    continuous: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    source: str = "manual"
    check: dict | None = None

    @property
    def empty(self) -> bool:
        return not self.discrete and not self.continuous

    def group(self) -> tuple[np.ndarray, np.ndarray]:
        """The discrete group with the identity first: (R [G, 3, 3], t [G, 3])."""
        Rs = [np.eye(3)] + [r for r, _ in self.discrete]
        ts = [np.zeros(3)] + [t for _, t in self.discrete]
        return np.stack(Rs), np.stack(ts)

    def transforms_json(self) -> dict:
        """The transforms alone (what a pool's identity depends on), metres."""
        return {
            "symmetries_discrete": [_matrix16(R, t) for R, t in self.discrete],
            "symmetries_continuous": [
                {"axis": [float(c) for c in a], "offset": [float(c) for c in o]} for a, o in self.continuous
            ],
        }

    def to_json(self) -> dict:
        d = {"units": "m", **self.transforms_json(), "source": self.source}
        if self.check is not None:
            d["check"] = self.check
        return d

    def scoring_transformations(self, max_sym_disc_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """(R [S, 3, 3], t [S, 3]) for ADI/MSSD/MSPD, discretised as bop_toolkit does (convert/symmetry.py)."""
        from keyloc.convert.symmetry import symmetry_transformations

        return symmetry_transformations(self.transforms_json(), max_sym_disc_step, unit_to_m=1.0)

    def describe(self) -> list[str]:
        out = [describe_transform(R, t) for R, t in self.discrete]
        out += [f"continuous about {_vec(a)} through {_vec(o)} m" for a, o in self.continuous]
        return out


def _matrix16(R: np.ndarray, t: np.ndarray) -> list[float]:
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t
    return [float(c) + 0.0 for c in M.ravel()]


def _vec(v) -> str:
    return "[" + ", ".join(f"{float(c) + 0.0:.4g}" for c in v) + "]"


def describe_transform(R: np.ndarray, t: np.ndarray) -> str:
    """'rotation by 180 deg about [0, 0, 1] (t [0, 0, 0] m)'."""
    a, ang = axis_angle(R)
    return f"rotation by {math.degrees(ang):.4g} deg about {_vec(a)} (t {_vec(t)} m)"


def _numbers(v, n: int, where: str) -> np.ndarray:
    if not (
        isinstance(v, list)
        and len(v) == n
        and all(isinstance(c, int | float) and not isinstance(c, bool) and math.isfinite(c) for c in v)
    ):
        raise SymmetryError(f"{where}: expected {n} finite numbers")
    return np.asarray(v, np.float64)


def close_group(elements: list[tuple[np.ndarray, np.ndarray]]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The non-identity elements of the group the given transforms generate (given ones first, in order); a
    product within CLOSE_RAD of a known element (the identity included) counts as that element."""
    out: list[tuple[np.ndarray, np.ndarray]] = []

    def known(R: np.ndarray) -> bool:
        if rotation_angle(R) < CLOSE_RAD:
            return True
        return any(rotation_angle(R.T @ Q) < CLOSE_RAD for Q, _ in out)

    for R, t in elements:
        if not known(R):
            out.append((R, t))
    frontier = list(out)
    while frontier:
        new = []
        for Ra, ta in frontier:
            for Rb, tb in [*out]:
                for R, t in ((Ra @ Rb, Ra @ tb + ta), (Rb @ Ra, Rb @ ta + tb)):
                    if not known(R):
                        if len(out) + 1 >= MAX_GROUP:
                            raise SymmetryError(
                                f"symmetries_discrete: the rotations do not close into a group of at most "
                                f"{MAX_GROUP} elements; declare rotations by exactly 360/n degrees"
                            )
                        out.append((R, t))
                        new.append((R, t))
        frontier = new
    return out


def parse_declaration(d: dict, unit_to_m: float = 1.0, where: str = "symmetries", source: str | None = None):
    """A Symmetries from a models_info-style dict (`unit_to_m` 1.0 for keyloc's metres, 0.001 for BOP's mm).
    A dict with "units" must say "m" (keyloc's own declaration)."""
    if not isinstance(d, dict):
        raise SymmetryError(f"{where}: must be an object with symmetries_discrete / symmetries_continuous")
    if "units" in d:
        if d["units"] != "m":
            raise SymmetryError(f"{where}.units must be 'm', got {d['units']!r}")
        unit_to_m = 1.0
    disc = d.get("symmetries_discrete", [])
    cont = d.get("symmetries_continuous", [])
    if not isinstance(disc, list) or not isinstance(cont, list):
        raise SymmetryError(f"{where}: symmetries_discrete and symmetries_continuous must be lists")
    elements = []
    for i, m in enumerate(disc):
        w = f"{where}.symmetries_discrete[{i}]"
        M = _numbers(m, 16, w).reshape(4, 4)
        if np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise SymmetryError(f"{w}: the last row must be [0, 0, 0, 1]")
        elements.append((_orthonormal(M[:3, :3], w), M[:3, 3] * unit_to_m))
    axes = []
    for i, c in enumerate(cont):
        w = f"{where}.symmetries_continuous[{i}]"
        if not isinstance(c, dict) or "axis" not in c:
            raise SymmetryError(f"{w}: must be an object with axis (and offset)")
        a = _numbers(c["axis"], 3, f"{w}.axis")
        if np.linalg.norm(a) < 1e-9:
            raise SymmetryError(f"{w}.axis: must not be zero")
        o = _numbers(c.get("offset", [0.0, 0.0, 0.0]), 3, f"{w}.offset") * unit_to_m
        axes.append((a / np.linalg.norm(a), o))
    if len(axes) > 1:
        raise SymmetryError(
            f"{where}: {len(axes)} continuous axes (a sphere-like object); one continuous axis at most"
        )
    src = source or (d.get("source") if isinstance(d.get("source"), str) else None) or "manual"
    check = d.get("check") if isinstance(d.get("check"), dict) else None
    return Symmetries(close_group(elements), axes, src, check)


def load_declaration(path: str | Path, obj_id: int | None = None, loaded=None) -> Symmetries:
    """A declaration from a file: a keyloc.symmetries sidecar, a keypoint-set file's `symmetries` field, or a BOP
    models_info.json (mm; the entry of `obj_id`, or of the mesh's obj_XXXXXX name) or one entry of it. With
    `loaded` (a LoadedMesh), a sidecar written for another mesh file (sha256) or scale is refused."""
    import re

    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise SymmetryError(f"{path}: cannot read JSON: {e}") from None
    if not isinstance(d, dict):
        raise SymmetryError(f"{path}: the top level must be an object")
    if d.get("format") == FORMAT:
        if d.get("version") != VERSION:
            raise SymmetryError(f"{path}: version must be {VERSION}, got {d.get('version')!r}")
        mesh = d.get("mesh")
        if loaded is not None and isinstance(mesh, dict):
            if mesh.get("sha256") not in (None, loaded.sha256):
                raise SymmetryError(
                    f"{path}: declared for another mesh file (sha256 {str(mesh['sha256'])[:12]}..., "
                    f"{loaded.path} is {loaded.sha256[:12]}...)"
                )
            scale = mesh.get("scale_to_m")
            if isinstance(scale, int | float) and not math.isclose(scale, loaded.scale_to_m, rel_tol=1e-12):
                raise SymmetryError(
                    f"{path}: declared with the mesh loaded at scale_to_m={scale}, now {loaded.scale_to_m} "
                    "(load it with the same --units)"
                )
        return parse_declaration(d, where=str(path), source=d.get("source") or f"file:{path.name}")
    if d.get("format") == "keyloc.keypoints":
        if d.get("symmetries") is None:
            raise SymmetryError(f"{path}: the keypoint-set file declares no symmetries")
        return parse_declaration(d["symmetries"], where=f"{path}: symmetries")
    if "symmetries_discrete" in d or "symmetries_continuous" in d:  # one models_info entry
        return parse_declaration(d, 1e-3, str(path), source=f"bop:{path.name}")
    if obj_id is None and loaded is not None:
        m = re.fullmatch(r"obj_(\d+)", Path(loaded.path).stem)
        obj_id = int(m.group(1)) if m else None
    if obj_id is None:
        raise SymmetryError(f"{path}: a models_info.json needs --obj-id (or a mesh named obj_XXXXXX)")
    entry = d.get(str(obj_id))
    if not isinstance(entry, dict):
        raise SymmetryError(f"{path}: no entry for obj_id {obj_id}")
    return parse_declaration(entry, 1e-3, f"{path}[{obj_id}]", source=f"bop:{path.name}#{obj_id}")


def sidecar_path(mesh_path: str | Path) -> Path:
    """Where a mesh's sidecar declaration lives: part.ply -> part.symmetries.json, next to it."""
    p = Path(mesh_path)
    return p.with_name(p.stem + ".symmetries.json")


def find_declaration(loaded) -> Symmetries | None:
    """The declaration training follows for a mesh (WHERE_READ): the sidecar next to it (sidecar_path), else
    None. Empty declarations give None. (A keypoint-set file's `symmetries` field is not read here.)"""
    side = sidecar_path(loaded.path)
    if side.exists():
        return as_symmetries(load_declaration(side, loaded=loaded))
    return None


def sidecar_json(sym: Symmetries, loaded) -> dict:
    """The keyloc.symmetries sidecar of a declaration for a LoadedMesh."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "mesh": {"path": str(loaded.path), "sha256": loaded.sha256, "scale_to_m": loaded.scale_to_m},
        **sym.to_json(),
    }


# ------------------------------------------------------------------------------------------------ checking


@dataclass
class Residual:
    """Surface distance after one transform: mean and 95th percentile (m), and whether it is within tolerance."""

    label: str
    R: np.ndarray
    t: np.ndarray
    mean_m: float
    p95_m: float
    ok: bool

    def line(self, diameter: float) -> str:
        return (
            f"{self.label}: mean {100 * self.mean_m / diameter:.3g} %, 95th pct {100 * self.p95_m / diameter:.3g} % "
            f"of the diameter -> {'maps the mesh onto itself' if self.ok else 'no'}"
        )


def surface_samples(mesh, n: int = CHECK_SAMPLES, seed: int = 0) -> np.ndarray:
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, np.float64)


def transform_residual(mesh, samples: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """(mean, 95th percentile) of the exact distance from the moved samples to the surface (m)."""
    import trimesh

    _, dist, _ = trimesh.proximity.closest_point(mesh, samples @ np.asarray(R).T + np.asarray(t))
    return float(np.mean(dist)), float(np.percentile(dist, 95))


def _tolerances(diameter: float, tolerance: float) -> tuple[float, float]:
    return tolerance * diameter, P95_FACTOR * tolerance * diameter


def check_symmetries(
    mesh, sym: Symmetries, diameter: float, tolerance: float = DEFAULT_TOLERANCE, raise_on_fail: bool = True
) -> list[Residual]:
    """Residuals of every group element and of each continuous axis (its worst of 5 angles); with
    `raise_on_fail`, a SymmetryError (check_failure's line) when one does not map the mesh onto itself."""
    samples = surface_samples(mesh)
    tm, tp = _tolerances(diameter, tolerance)
    out = []
    for i, (R, t) in enumerate(sym.discrete):
        mean, p95 = transform_residual(mesh, samples, R, t)
        out.append(Residual(f"symmetries_discrete[{i}] ({describe_transform(R, t)})", R, t, mean, p95,
                            mean <= tm and p95 <= tp))  # fmt: skip
    for i, (a, o) in enumerate(sym.continuous):
        per_angle = []
        for ang in CONTINUOUS_CHECK_ANGLES:
            R = rotation_about_axis(ang, a)
            t = o - R @ o
            mean, p95 = transform_residual(mesh, samples, R, t)
            per_angle.append(Residual(
                f"symmetries_continuous[{i}] (about {_vec(a)} through {_vec(o)} m, at {math.degrees(ang):.0f} deg)",
                R, t, mean, p95, mean <= tm and p95 <= tp,
            ))  # fmt: skip
        out.append(max(per_angle, key=lambda r: (not r.ok, r.mean_m / tm + r.p95_m / tp)))
    if raise_on_fail:
        msg = check_failure(out, diameter, tolerance)
        if msg is not None:
            raise SymmetryError(msg)
    return out


def check_failure(
    residuals: list[Residual], diameter: float, tolerance: float = DEFAULT_TOLERANCE
) -> str | None:
    """One line naming the worst element that does not map the mesh onto itself and its surface distance, or
    None when all do."""
    tm, tp = _tolerances(diameter, tolerance)
    bad = [r for r in residuals if not r.ok]
    if not bad:
        return None
    r = max(bad, key=lambda r: r.mean_m / tm + r.p95_m / tp)
    return (
        f"{r.label} does not map the mesh onto itself: surface distance after the transform mean "
        f"{r.mean_m * 1e3:.3g} mm, 95th percentile {r.p95_m * 1e3:.3g} mm (tolerance {tm * 1e3:.3g} / "
        f"{tp * 1e3:.3g} mm, {100 * tolerance:.3g} / {100 * P95_FACTOR * tolerance:.3g} % of the diameter "
        f"{diameter * 1e3:.4g} mm)"
    )


def with_check(sym: Symmetries, residuals: list[Residual], diameter: float, tolerance: float) -> Symmetries:
    """The declaration with its check record (worst residual, tolerances) for the file."""
    if not residuals:
        return dataclasses.replace(sym, check=None)
    tm, tp = _tolerances(diameter, tolerance)
    return dataclasses.replace(
        sym,
        check={
            "worst_mean_m": max(r.mean_m for r in residuals),
            "worst_p95_m": max(r.p95_m for r in residuals),
            "tolerance_mean_m": tm,
            "tolerance_p95_m": tp,
            "samples": CHECK_SAMPLES,
        },
    )


# ------------------------------------------------------------------------------------------------ detection


@dataclass
class Candidate:
    """One tested candidate: a continuous axis or an n-fold rotation about an axis through `point`."""

    axis: np.ndarray
    point: np.ndarray
    order: int  # n of the n-fold rotation tested; 0 = continuous
    axis_kind: str  # "x", "y", "z" (mesh frame) or "principal"
    screen_m: float  # k-d tree screening residual (mean, minus the sampling floor)
    mean_m: float | None = None  # exact check (None: not screened in)
    p95_m: float | None = None
    accepted: bool = False

    @property
    def name(self) -> str:
        what = "continuous" if self.order == 0 else f"C{self.order} ({360 / self.order:.4g} deg)"
        return f"{what} about {_vec(self.axis)} ({self.axis_kind}) through {_vec(self.point)} m"


@dataclass
class Detection:
    candidates: list[Candidate]
    symmetries: Symmetries  # the accepted candidates as a declaration (empty when none)
    diameter: float
    tolerance: float
    note: str | None = None

    def lines(self) -> list[str]:
        d = self.diameter
        out = []
        for c in self.candidates:
            if c.mean_m is None:
                res = f"screened out (k-d residual {100 * c.screen_m / d:.3g} % of d)"
            else:
                res = f"mean {100 * c.mean_m / d:.3g} %, 95th pct {100 * c.p95_m / d:.3g} % of d"
            out.append(f"{'ACCEPT' if c.accepted else 'reject'}  {c.name}: {res}")
        return out


def surface_moments(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(area-weighted centroid, principal axes [3, 3] as columns, ascending second moments) of the surface,
    exact per triangle: integral of x x^T over a triangle = A/12 (sum v v^T + (sum v)(sum v)^T)."""
    tri = np.asarray(mesh.triangles, np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    A = area.sum()
    c = (area[:, None] * tri.mean(axis=1)).sum(0) / A
    q = tri - c
    s = q.sum(axis=1)
    second = np.einsum("f,fvi,fvj->ij", area, q, q) + np.einsum("f,fi,fj->ij", area, s, s)
    _, axes = np.linalg.eigh(second / (12.0 * A))
    return c, axes


def _candidate_axes(mesh) -> tuple[np.ndarray, list[tuple[np.ndarray, str]]]:
    c, axes = surface_moments(mesh)
    out: list[tuple[np.ndarray, str]] = []
    for a, kind in [*zip(np.eye(3), "xyz"), *((v, "principal") for v in axes.T)]:
        a = a / np.linalg.norm(a)
        if any(abs(float(a @ b)) > math.cos(SAME_ROTATION_RAD) for b, _ in out):
            continue  # the mesh frame's axis is kept: an exact axis keeps the labels exact
        k = int(np.argmax(np.abs(a)))
        out.append((a if a[k] > 0 else -a, kind))
    return c, out


def _axis_point(c: np.ndarray, a: np.ndarray, scale: float) -> np.ndarray:
    """The point of the axis through c nearest the origin, with round-off below 1e-9 of `scale` set to 0 (so a
    symmetry about an axis through the origin gets t = 0 exactly)."""
    p = c - (c @ a) * a
    return np.where(np.abs(p) < 1e-9 * scale, 0.0, p)


def detect_symmetries(
    mesh, diameter: float, tolerance: float = DEFAULT_TOLERANCE, max_order: int = MAX_ORDER
) -> Detection:
    """Candidates and the symmetries that pass the exact check (module doc)."""
    import trimesh
    from scipy.spatial import cKDTree

    dense, _ = trimesh.sample.sample_surface(mesh, 20000, seed=1)
    probe, _ = trimesh.sample.sample_surface(mesh, 2000, seed=2)
    tree = cKDTree(np.asarray(dense))
    probe = np.asarray(probe, np.float64)
    floor = float(tree.query(probe)[0].mean())  # the NN distance of unmoved points: sampling alone
    samples = surface_samples(mesh)
    tm, tp = _tolerances(diameter, tolerance)

    def screen(R, t) -> float:
        return float(tree.query(probe @ R.T + t)[0].mean()) - floor

    def exact(cand: Candidate, rotations) -> None:
        worst = (0.0, 0.0)
        for R, t in rotations:
            m, p = transform_residual(mesh, samples, R, t)
            worst = (max(worst[0], m), max(worst[1], p))
        cand.mean_m, cand.p95_m = worst
        cand.accepted = worst[0] <= tm and worst[1] <= tp

    c, axes = _candidate_axes(mesh)
    cands: list[Candidate] = []
    continuous: list[Candidate] = []
    discrete: list[Candidate] = []
    for a, kind in axes:
        p = _axis_point(c, a, diameter)

        def rot(angle: float, a=a, p=p):
            R = rotation_about_axis(angle, a)
            return R, p - R @ p

        rs = [rot(x) for x in CONTINUOUS_DETECT_ANGLES]
        cc = Candidate(a, p, 0, kind, max(screen(R, t) for R, t in rs))
        cands.append(cc)
        if cc.screen_m <= 2 * tm:
            exact(cc, rs)
            if cc.accepted:
                continuous.append(cc)
                continue
        best = None
        for n in range(max_order, 1, -1):
            R, t = _exact_turn(a, n, p)
            cn = Candidate(a, p, n, kind, screen(R, t))
            if best is None or cn.screen_m < best.screen_m:
                best = cn
            if cn.screen_m <= 2 * tm:
                exact(cn, [(R, t)])
                if cn.accepted:
                    best = cn
                    break
        cands.append(best)
        if best.accepted:
            discrete.append(best)
    note = None
    if len(continuous) > 1:
        note = f"{len(continuous)} continuous axes (a sphere-like object): not declared; declare one by hand"
        return Detection(cands, Symmetries(source="auto"), diameter, tolerance, note)
    elements = []
    for cn in discrete:
        if continuous and abs(float(cn.axis @ continuous[0].axis)) > math.cos(SAME_ROTATION_RAD):
            continue  # a turn about the continuous axis adds nothing
        if continuous and elements:
            continue  # one flip perpendicular to a continuous axis gives all the others
        elements.append(_exact_turn(cn.axis, cn.order, cn.point))
    sym = Symmetries(close_group(elements), [(cc.axis, cc.point) for cc in continuous], source="auto")
    return Detection(cands, sym, diameter, tolerance, note)


def _exact_turn(a: np.ndarray, n: int, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation by 2 pi / n about axis a through p; half and quarter turns about a mesh-frame axis come out as
    exact signed permutations (cos and sin of pi/2 are not exact in floating point)."""
    R = rotation_about_axis(2 * math.pi / n, a)
    if n in (2, 4) and np.count_nonzero(np.abs(a) > 1e-15) == 1:
        R = np.round(R)
    t = p - R @ p
    return R, np.where(np.abs(t) < 1e-15, 0.0, t)


# ------------------------------------------------------------------------------------------------ canonical labels


def as_symmetries(sym) -> Symmetries | None:
    """A Symmetries from a declaration dict, a Symmetries, or None (None and empty declarations give None)."""
    if sym is None:
        return None
    if isinstance(sym, dict):
        sym = parse_declaration(sym)
    if not isinstance(sym, Symmetries):
        raise TypeError(f"symmetries: expected a declaration dict or Symmetries, got {type(sym).__name__}")
    return None if sym.empty else sym


def canonical_pose(
    R: np.ndarray, t: np.ndarray, sym: Symmetries, reference: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The equivalent pose (R R_s, R t_s + t) whose rotation is closest to `reference` (default the identity).

    Closest: the largest tr(ref^T R R_s) (the geodesic angle is a decreasing function of it). With a continuous
    axis a (through o), for each discrete element D: M = D_R ref^T R, and tr(M C(theta)) =
    A cos(theta) + B sin(theta) + const with A = tr M - a^T M a, B = tr(M [a]x), so theta = atan2(B, A).
    Exact ties are broken by the rotation's entries, so the result is a function of the set of equivalent poses
    only (not of which member was given)."""
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    ref = np.eye(3) if reference is None else np.asarray(reference, np.float64)
    Rg, tg = sym.group()
    best = None
    for Rd, td in zip(Rg, tg):
        if sym.continuous:
            a, o = sym.continuous[0]
            M = Rd @ ref.T @ R
            A = np.trace(M) - a @ M @ a
            B = a @ np.array([M[1, 2] - M[2, 1], M[2, 0] - M[0, 2], M[0, 1] - M[1, 0]])  # tr(M [a]x)
            theta = math.atan2(B, A) if abs(A) + abs(B) > 1e-15 else 0.0
            Rc = rotation_about_axis(theta, a)
            Rs, ts = Rc @ Rd, Rc @ td + (o - Rc @ o)
        else:
            Rs, ts = Rd, td
        Rn = R @ Rs
        tn = R @ ts + t
        key = (float(np.trace(ref.T @ Rn)), tuple(Rn.ravel()), tuple(tn))
        if best is None or key > best[0]:
            best = (key, Rn, tn)
    return best[1], best[2]
