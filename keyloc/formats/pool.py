"""The view pool on disk (`keyloc.pool` v1): object-only renders with exact ground truth, rendered once and
composited onto many backgrounds at training time. No rendering here (numpy, OpenCV and JSON only), so the
training side reads pools without importing GL.

    POOL/manifest.json          format, version, identity (seed, randomization, mesh and keypoint hashes),
                                n_views, shard_size, image_size, object geometry, conventions, units
    POOL/keypoints.json         the keypoint-set file the ground truth was made with (keyloc.keypoints v1)
    POOL/shards/%06d.bin        the PNG patches of views [k * shard_size, (k + 1) * shard_size), concatenated
    POOL/shards/%06d.json       one record per view of that shard (below); written after the .bin

A view is the object alone, lit by the frame's random lights, cut tight to its silhouette: an RGBA patch
(alpha 255 on the silhouette, 0 elsewhere) whose pixel [0, 0] is the full image's pixel `origin` = (x0, y0).
Its record (metres, OpenCV camera and pixels, integer coordinates at pixel centres):

    index, offset, length          the view and its PNG's byte range in the shard's .bin
    origin [x0, y0], size [w, h]   where the patch sits in the full W x H image
    K, R, t                        the full image's intrinsics and T_cam_model (x_cam = R x_model + t)
    uv [K][2], z [K], vis [K]      keypoints in full-image pixels, camera depth, visibility codes
                                   (0 outside the image, 2 self-occluded, 3 visible; no other objects)
    box [x_min, y_min, x_max, y_max]   pixel centres of the whole silhouette (amodal; may leave the image)
    px_count                       silhouette pixels

Complete or absent: every file goes through a temporary name and os.replace, the .bin before its .json, and a
shard is finished exactly when its .json exists. A killed run leaves at most temporary files, which the next run
deletes; since a view depends on (seed, index) only, the resumed pool is byte-identical to an unbroken one.

Several writers at once (scene services sharing one pool's shards): keypoints.json, then manifest.json, are each
created only where absent (a complete temporary hard-linked to the name), so exactly one writer creates the pool
and the others find it and check its identity; a folder without a manifest may hold only a pool being created
(its keypoints.json with the same bytes, temporaries). A writer whose temporary another writer's clean-up deleted
writes it again. The folder then holds the bytes one writer alone would have written.
"""

from __future__ import annotations

import json
import mmap
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

POOL_FORMAT = "keyloc.pool"
POOL_VERSION = 1
SHARD_SIZE = 64


class PoolError(ValueError):
    """A pool folder that cannot be used as asked: missing, another format or version, another identity."""


@dataclass
class PoolView:
    """One object-only view and its ground truth (full-image pixels; see the module doc)."""

    index: int
    rgba: np.ndarray  # uint8 [h, w, 4]
    origin: tuple[int, int]  # (x0, y0) of rgba[0, 0] in the full image
    image_size: tuple[int, int]  # (W, H)
    K: np.ndarray  # [3, 3]
    R: np.ndarray  # [3, 3]
    t: np.ndarray  # [3] metres
    uv: np.ndarray  # [K, 2] float64
    z: np.ndarray  # [K] float64 metres
    vis: np.ndarray  # [K] int64
    box: np.ndarray  # [4] float64 x_min, y_min, x_max, y_max (pixel centres)
    px_count: int

    def record(self) -> dict:
        """The JSON record of this view (without the byte range, which the shard writer adds)."""
        h, w = self.rgba.shape[:2]
        return {
            "index": int(self.index),
            "origin": [int(self.origin[0]), int(self.origin[1])],
            "size": [int(w), int(h)],
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "K": np.asarray(self.K, np.float64).tolist(),
            "R": np.asarray(self.R, np.float64).tolist(),
            "t": np.asarray(self.t, np.float64).tolist(),
            "uv": np.asarray(self.uv, np.float64).tolist(),
            "z": np.asarray(self.z, np.float64).tolist(),
            "vis": [int(v) for v in self.vis],
            "box": [float(v) for v in self.box],
            "px_count": int(self.px_count),
        }

    @classmethod
    def from_record(cls, rec: dict, rgba: np.ndarray) -> PoolView:
        return cls(
            index=int(rec["index"]),
            rgba=rgba,
            origin=(int(rec["origin"][0]), int(rec["origin"][1])),
            image_size=(int(rec["image_size"][0]), int(rec["image_size"][1])),
            K=np.asarray(rec["K"], np.float64),
            R=np.asarray(rec["R"], np.float64),
            t=np.asarray(rec["t"], np.float64),
            uv=np.asarray(rec["uv"], np.float64).reshape(-1, 2),
            z=np.asarray(rec["z"], np.float64),
            vis=np.asarray(rec["vis"], np.int64),
            box=np.asarray(rec["box"], np.float64),
            px_count=int(rec["px_count"]),
        )


def encode_rgba(rgba: np.ndarray) -> bytes:
    """PNG bytes of a uint8 HxWx4 RGBA patch (deterministic for the same array; zlib level 1, fast)."""
    if rgba.size == 0:
        return b""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def decode_rgba(data: bytes | memoryview, size: tuple[int, int]) -> np.ndarray:
    """The uint8 HxWx4 RGBA patch of encode_rgba's bytes; `size` (w, h) is checked."""
    w, h = size
    if w == 0 or h == 0:
        return np.zeros((h, w, 4), np.uint8)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.shape != (h, w, 4):
        got = None if img is None else img.shape
        raise PoolError(f"a pool patch does not decode to {h}x{w}x4 (got {got})")
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)


# ---------------------------------------------------------------------------------------------------------
# writing


def _atomic_write(path: Path, data: bytes, tries: int = 5) -> None:
    """Write through a temporary name and os.replace. Another writer of the same pool (a second scene service)
    may delete the temporary in flight (clear_temporaries, which cannot tell a killed run's from a live one's);
    the write is then made again."""
    from keyloc.formats.bop_writer import atomic_write_bytes

    for attempt in range(tries):
        try:
            atomic_write_bytes(path, data)
            return
        except FileNotFoundError:
            if attempt == tries - 1 or not path.parent.is_dir():
                raise


def _create_file(path: Path, data: bytes) -> bool:
    """Create `path` holding `data`, complete, only if it does not exist yet (a temporary hard-linked to the
    name: of several writers exactly one creates it). Returns False if it existed already. On a file system
    without hard links it falls back to os.replace (the last of writers with the same bytes wins)."""
    import os
    import secrets

    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(6)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        except OSError:  # no hard links here (some network or FUSE file systems)
            if path.exists():
                return False
            os.replace(tmp, path)
        return True
    finally:
        tmp.unlink(missing_ok=True)


def shard_paths(root: Path, shard: int) -> tuple[Path, Path]:
    return root / "shards" / f"{shard:06d}.bin", root / "shards" / f"{shard:06d}.json"


def shard_range(shard: int, n_views: int, shard_size: int = SHARD_SIZE) -> range:
    return range(shard * shard_size, min(n_views, (shard + 1) * shard_size))


def n_shards(n_views: int, shard_size: int = SHARD_SIZE) -> int:
    return (n_views + shard_size - 1) // shard_size


def write_shard(root: str | Path, shard: int, views: list[PoolView]) -> None:
    """Write one shard: the concatenated PNGs, then the records that make it finished."""
    root = Path(root)
    bin_path, json_path = shard_paths(root, shard)
    chunks, records, offset = [], [], 0
    for v in views:
        png = encode_rgba(v.rgba)
        rec = v.record()
        rec.update(offset=offset, length=len(png))
        records.append(rec)
        chunks.append(png)
        offset += len(png)
    _atomic_write(bin_path, b"".join(chunks))
    _atomic_write(json_path, (json.dumps({"shard": shard, "views": records}) + "\n").encode())


def finished_shards(root: str | Path) -> set[int]:
    d = Path(root) / "shards"
    if not d.is_dir():
        return set()
    return {int(p.stem) for p in d.glob("*.json") if p.stem.isdigit()}


def clear_temporaries(root: str | Path) -> int:
    d = Path(root) / "shards"
    n = 0
    if d.is_dir():
        for p in d.iterdir():
            if p.name.startswith(".") and p.name.endswith(".tmp"):
                p.unlink(missing_ok=True)
                n += 1
    return n


STATIC_FILES = ("manifest.json", "keypoints.json")


def is_creation_file(name: str) -> bool:
    """Whether a file of this name, in a pool folder without a manifest, may belong to a pool being created:
    its keypoints.json or a temporary of the two static files."""
    return name == "keypoints.json" or _is_static_temporary(name)


def _is_static_temporary(name: str) -> bool:
    return name.startswith(tuple(f".{f}." for f in STATIC_FILES)) and name.endswith(".tmp")


def _check_identity(root: Path, old: dict, manifest: dict) -> None:
    if old.get("identity") != manifest["identity"]:
        diff = sorted(
            k for k in manifest["identity"] if (old.get("identity") or {}).get(k) != manifest["identity"][k]
        )
        raise PoolError(
            f"{root} holds another pool (differs in: {', '.join(diff) or 'identity'}); "
            "choose another folder or delete it"
        )


def write_manifest(root: str | Path, manifest: dict, keypoints_json: dict) -> None:
    """Create the pool's static files, or check that an existing pool has the same identity (PoolError); a
    larger n_views than the manifest's extends the pool.

    Safe for several writers at once (scene services sharing one new pool's shards): keypoints.json, then
    manifest.json, are each created only where absent, so the first writer creates the pool and the others find
    it and check its identity. A folder without a manifest may hold only a pool being created (its
    keypoints.json with the same bytes, temporaries of the two files); anything else is refused. The manifest
    exists exactly when both files are complete."""
    root = Path(root)
    path = root / "manifest.json"
    kp_path = root / "keypoints.json"
    kp_bytes = (json.dumps(keypoints_json, indent=1) + "\n").encode()
    data = (json.dumps(manifest, indent=1) + "\n").encode()
    if root.exists() and not root.is_dir():
        raise PoolError(f"{root} exists and is not a folder")
    if not path.exists():
        strays = sorted(
            p.name
            for p in (root.iterdir() if root.is_dir() else ())
            if not _is_static_temporary(p.name)
            and not (p.name == "keypoints.json" and _same_bytes(p, kp_bytes))
        )
        # a pool another writer finished meanwhile shows its files: look again for its manifest
        if strays and not path.exists():
            raise PoolError(
                f"{root} is not empty and holds no pool manifest ({', '.join(strays[:3])}"
                f"{', ...' if len(strays) > 3 else ''}); choose an empty or new folder"
            )
    if not path.exists():
        root.mkdir(parents=True, exist_ok=True)
        if not _create_file(kp_path, kp_bytes) and not _same_bytes(kp_path, kp_bytes):
            if not path.exists():
                raise PoolError(
                    f"{root} is not empty and holds no pool manifest (keypoints.json of another keypoint "
                    "set); choose an empty or new folder"
                )
        elif _create_file(path, data):
            return  # this writer created the pool
    old = read_manifest(root)  # the pool there, made earlier or by another writer just now
    _check_identity(root, old, manifest)
    if int(old.get("n_views", 0)) >= int(manifest["n_views"]):
        return
    _atomic_write(kp_path, kp_bytes)
    _atomic_write(path, data)


def _same_bytes(path: Path, data: bytes) -> bool:
    try:
        return path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data
    except FileNotFoundError:
        return False


def read_manifest(root: str | Path) -> dict:
    root = Path(root)
    path = root / "manifest.json"
    if not path.is_file():
        raise PoolError(f"{root}: no manifest.json (not a keyloc pool)")
    try:
        m = json.loads(path.read_text())
    except ValueError as e:
        raise PoolError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(m, dict) or m.get("format") != POOL_FORMAT:
        raise PoolError(
            f"{path}: format is {m.get('format') if isinstance(m, dict) else None!r}, not {POOL_FORMAT!r}"
        )
    if m.get("version") != POOL_VERSION:
        raise PoolError(
            f"{path}: {POOL_FORMAT} version {m.get('version')!r} is not supported (want {POOL_VERSION})"
        )
    return m


# ---------------------------------------------------------------------------------------------------------
# reading


class Pool:
    """A finished (or partly finished) pool, read lazily: records in memory, PNG bytes memory-mapped and decoded
    on access. `keypoints_sha256` (and `mesh_sha256`), when given, must match the pool's."""

    def __init__(
        self, root: str | Path, keypoints_sha256: str | None = None, mesh_sha256: str | None = None
    ) -> None:
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        ident = self.manifest["identity"]
        if keypoints_sha256 and keypoints_sha256 != ident.get("keypoints_sha256"):
            raise PoolError(
                f"{self.root}: made for keypoint set {ident.get('keypoints_sha256')}, not {keypoints_sha256}"
            )
        if mesh_sha256 and mesh_sha256 != ident.get("mesh_sha256"):
            raise PoolError(f"{self.root}: made for mesh {ident.get('mesh_sha256')}, not {mesh_sha256}")
        self.keypoints_json = json.loads((self.root / "keypoints.json").read_text())
        self._records: list[dict] = []
        self._maps: list[mmap.mmap | bytes] = []
        self._where: list[int] = []  # record index -> map index
        for shard in sorted(finished_shards(self.root)):
            bin_path, json_path = shard_paths(self.root, shard)
            recs = json.loads(json_path.read_text())["views"]
            size = bin_path.stat().st_size
            if size:
                with open(bin_path, "rb") as f:
                    data: mmap.mmap | bytes = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            else:
                data = b""
            if recs and recs[-1]["offset"] + recs[-1]["length"] != size:
                raise PoolError(
                    f"{bin_path}: {size} bytes, its records say {recs[-1]['offset'] + recs[-1]['length']}"
                )
            self._maps.append(data)
            for r in recs:
                self._records.append(r)
                self._where.append(len(self._maps) - 1)
        self.indices = np.array([r["index"] for r in self._records], np.int64)

    def __len__(self) -> int:
        return len(self._records)

    @property
    def keypoints_sha256(self) -> str:
        return str(self.manifest["identity"]["keypoints_sha256"])

    @property
    def image_size(self) -> tuple[int, int]:
        w, h = self.manifest["image_size"]
        return int(w), int(h)

    def record(self, i: int) -> dict:
        return self._records[i]

    def view(self, i: int) -> PoolView:
        """The i-th stored view (i counts finished views, not pool indices), decoded."""
        rec = self._records[i]
        data = self._maps[self._where[i]]
        png = memoryview(data)[rec["offset"] : rec["offset"] + rec["length"]]
        return PoolView.from_record(rec, decode_rgba(png, tuple(rec["size"])))

    def nbytes(self) -> int:
        """Bytes of encoded patches held (memory-mapped)."""
        return int(sum(len(m) for m in self._maps))

    def close(self) -> None:
        for m in self._maps:
            if isinstance(m, mmap.mmap):
                m.close()
        self._maps = []


def pool_object(manifest: dict) -> dict:
    """The manifest's object geometry (metres, model frame): diameter_m, sphere_centre_m, sphere_radius_m."""
    return dict(manifest["object"])
