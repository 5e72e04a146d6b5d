"""The keypoint-set file `keyloc.keypoints` v1 (docs/formats.md), its canonical hash, and validation against a mesh.

```
{"format": "keyloc.keypoints", "version": 1, "units": "m",
 "mesh": {"path": "...", "sha256": "<of the file bytes>", "scale_to_m": 0.001},
 "frame": "mesh",
 "keypoints": [{"name": "kp00", "xyz": [x, y, z], "normal": [nx, ny, nz], "source": "...", "link": null}],
 "seeder": {"method": "...", "seed": 0, "n": 12, "views": 24, "min_spacing_m": 0.005},
 "sha256": "<canonical hash>"}
```
Canonical hash: sha256 of the UTF-8 bytes of `json.dumps([[name, [x, y, z]], ...], separators=(",", ":"))`
with each coordinate `round(c, 9) + 0.0` (metres rounded to 1e-9; `+ 0.0` turns -0.0 into 0.0), in file order.
It depends only on names and positions (not normals, sources or the mesh path), so it identifies the keypoint
definition that a checkpoint was trained on. `xyz` is in metres in the mesh file's own frame (never re-centred).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "keyloc.keypoints"
VERSION = 1
SOURCES = ("manual", "random", "fps", "orb", "sift", "surf", "doh", "imported")


class KeypointFileError(ValueError):
    """A keypoint-set file that is malformed or does not match its mesh."""


@dataclass
class Keypoint:
    name: str
    xyz: list[float]  # metres, mesh frame
    normal: list[float] | None = None
    source: str = "manual"
    link: str | None = None


@dataclass
class MeshRef:
    path: str
    sha256: str
    scale_to_m: float


@dataclass
class Seeder:
    method: str
    seed: int | None = None
    n: int | None = None
    views: int | None = None
    min_spacing_m: float | None = None


@dataclass
class KeypointSet:
    mesh: MeshRef
    keypoints: list[Keypoint]
    seeder: Seeder | None = None
    units: str = "m"
    frame: str = "mesh"
    warnings: list[str] = field(default_factory=list)  # not stored; what loading or seeding noticed

    @property
    def xyz(self) -> np.ndarray:
        return np.array([k.xyz for k in self.keypoints], np.float64).reshape(-1, 3)

    @property
    def names(self) -> list[str]:
        return [k.name for k in self.keypoints]

    @property
    def sha256(self) -> str:
        return canonical_sha256(self.names, self.xyz)

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "units": self.units,
            "mesh": {"path": self.mesh.path, "sha256": self.mesh.sha256, "scale_to_m": self.mesh.scale_to_m},
            "frame": self.frame,
            "keypoints": [
                {
                    "name": k.name,
                    "xyz": [float(c) for c in k.xyz],
                    "normal": None if k.normal is None else [float(c) for c in k.normal],
                    "source": k.source,
                    "link": k.link,
                }
                for k in self.keypoints
            ],
            "seeder": None if self.seeder is None else dict(self.seeder.__dict__),
            "sha256": self.sha256,
        }


def canonical_json(names: list[str], xyz: np.ndarray) -> str:
    rows = [
        [str(n), [round(float(c), 9) + 0.0 for c in p]] for n, p in zip(names, np.asarray(xyz).reshape(-1, 3))
    ]
    return json.dumps(rows, separators=(",", ":"))


def canonical_sha256(names: list[str], xyz: np.ndarray) -> str:
    """sha256 of the canonical JSON of [[name, xyz rounded to 1e-9 m], ...] (module docstring)."""
    return hashlib.sha256(canonical_json(names, xyz).encode("utf-8")).hexdigest()


def _req(d: dict, key: str, kind, where: str):
    if key not in d:
        raise KeypointFileError(f"{where}: missing {key!r}")
    v = d[key]
    if kind is not None and not isinstance(v, kind):
        raise KeypointFileError(f"{where}.{key}: expected {kind}, got {type(v).__name__}")
    return v


def _vec3(v, where: str) -> list[float]:
    if not (
        isinstance(v, list)
        and len(v) == 3
        and all(isinstance(c, int | float) and not isinstance(c, bool) for c in v)
    ):
        raise KeypointFileError(f"{where}: expected 3 numbers")
    if not all(math.isfinite(c) for c in v):
        raise KeypointFileError(f"{where}: must be finite")
    return [float(c) for c in v]


def from_json(d: dict) -> KeypointSet:
    """Parse and check the structure and the stored hash (not the mesh; see `validate_against_mesh`)."""
    if not isinstance(d, dict):
        raise KeypointFileError("keypoint file: top level must be an object")
    if d.get("format") != FORMAT:
        raise KeypointFileError(f"format must be {FORMAT!r}, got {d.get('format')!r}")
    if d.get("version") != VERSION:
        raise KeypointFileError(f"version must be {VERSION}, got {d.get('version')!r}")
    if d.get("units") != "m":
        raise KeypointFileError(f"units must be 'm', got {d.get('units')!r}")
    if d.get("frame", "mesh") != "mesh":
        raise KeypointFileError(f"frame must be 'mesh', got {d.get('frame')!r}")
    m = _req(d, "mesh", dict, "file")
    mesh = MeshRef(
        path=_req(m, "path", str, "mesh"),
        sha256=_req(m, "sha256", str, "mesh"),
        scale_to_m=float(_req(m, "scale_to_m", int | float, "mesh")),
    )
    kps = []
    for i, k in enumerate(_req(d, "keypoints", list, "file")):
        where = f"keypoints[{i}]"
        if not isinstance(k, dict):
            raise KeypointFileError(f"{where}: must be an object")
        source = _req(k, "source", str, where)
        if source not in SOURCES:
            raise KeypointFileError(f"{where}.source must be one of {SOURCES}, got {source!r}")
        normal = k.get("normal")
        kps.append(
            Keypoint(
                name=_req(k, "name", str, where),
                xyz=_vec3(_req(k, "xyz", list, where), f"{where}.xyz"),
                normal=None if normal is None else _vec3(normal, f"{where}.normal"),
                source=source,
                link=k.get("link"),
            )
        )
    if not kps:
        raise KeypointFileError("keypoints: the list is empty")
    names = [k.name for k in kps]
    if len(set(names)) != len(names):
        raise KeypointFileError("keypoints: names must be unique")
    s = d.get("seeder")
    seeder = None
    if isinstance(s, dict):
        seeder = Seeder(**{k: s.get(k) for k in ("method", "seed", "n", "views", "min_spacing_m")})
    ks = KeypointSet(mesh=mesh, keypoints=kps, seeder=seeder)
    stored = _req(d, "sha256", str, "file")
    if stored != ks.sha256:
        raise KeypointFileError(f"sha256 {stored} does not match the keypoints (canonical hash {ks.sha256})")
    return ks


def surface_distance(mesh, points: np.ndarray) -> np.ndarray:
    """Distance (N,) of points to the mesh surface (trimesh's closest-point query)."""
    import trimesh

    _, dist, _ = trimesh.proximity.closest_point(mesh, np.asarray(points, np.float64).reshape(-1, 3))
    return np.asarray(dist, np.float64)


def validate_against_mesh(ks: KeypointSet, loaded, max_dist_m: float | None = None) -> None:
    """Check the file's mesh hash and scale against a LoadedMesh, and that every keypoint lies on its surface
    (within `max_dist_m`, default 1e-3 of the diameter)."""
    if ks.mesh.sha256 != loaded.sha256:
        raise KeypointFileError(
            f"mesh sha256 mismatch: the keypoints were defined on {ks.mesh.sha256[:12]}..., "
            f"the mesh {loaded.path} is {loaded.sha256[:12]}..."
        )
    if not math.isclose(ks.mesh.scale_to_m, loaded.scale_to_m, rel_tol=1e-12):
        raise KeypointFileError(
            f"mesh scale mismatch: the keypoints used scale_to_m={ks.mesh.scale_to_m}, the mesh was loaded with "
            f"{loaded.scale_to_m} (units {loaded.units_chosen}); load it with the same units"
        )
    tol = 1e-3 * loaded.diameter if max_dist_m is None else max_dist_m
    dist = surface_distance(loaded.mesh, ks.xyz)
    bad = np.nonzero(dist > tol)[0]
    if len(bad):
        worst = int(bad[np.argmax(dist[bad])])
        raise KeypointFileError(
            f"{len(bad)} keypoint(s) are off the mesh surface by more than {tol:.3g} m "
            f"(worst {ks.keypoints[worst].name}: {dist[worst]:.3g} m)"
        )


def load_keypoints(path: str | Path, loaded=None, max_dist_m: float | None = None) -> KeypointSet:
    """Read a keypoint-set file; with `loaded` (a LoadedMesh) also validate it against the mesh."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise KeypointFileError(f"{path}: cannot read JSON: {e}") from None
    ks = from_json(d)
    if loaded is not None:
        validate_against_mesh(ks, loaded, max_dist_m)
    return ks


def save_keypoints(ks: KeypointSet, path: str | Path) -> Path:
    """Write atomically: to `<path>.tmp`, then os.replace onto `path`."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(ks.to_json(), indent=1) + "\n")
    os.replace(tmp, path)
    return path


@dataclass
class ModelKeypoints:
    """What image -> pose needs of a keypoint set: names, model-frame xyz (m), the set's sha256 (None where the
    set has none, e.g. a robot's), the mesh it was made on (resolved path) and the file it came from."""

    names: list[str]
    xyz: np.ndarray  # [K, 3] metres
    sha256: str | None
    mesh_path: Path | None = None
    scale_to_m: float = 1.0
    path: Path | None = None


def load_model_keypoints(path: str | Path) -> ModelKeypoints:
    """A keypoint-set file read with load_keypoints (format, version, units and the canonical sha256 checked),
    as ModelKeypoints. A relative mesh path is resolved against the current folder first, then the file's
    folder. Raises KeypointFileError (a ValueError) on a bad file."""
    path = Path(path)
    ks = load_keypoints(path)
    mesh_path = None
    if ks.mesh.path:
        mesh_path = Path(ks.mesh.path)
        if not mesh_path.is_absolute() and not mesh_path.exists():
            mesh_path = path.parent / mesh_path
    return ModelKeypoints(ks.names, ks.xyz, ks.sha256, mesh_path, float(ks.mesh.scale_to_m), path)
