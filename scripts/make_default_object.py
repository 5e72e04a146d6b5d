"""Make keyloc's bundled default object and default camera, deterministically from a fixed seed.

    python scripts/make_default_object.py [--out keyloc/assets.py] [--seed 2026]

Writes `default_object/default_object.{obj,mtl,png}`, `default_object/LICENSE` and `default_camera.json` under
--out. Running it again with the same seed rewrites the same bytes (tests/test_default_object.py checks this), so
the committed files are reproducible from this script alone.

The object ("stepped block"), in metres, origin at its bounding-box centre:
- an L-shaped block 80 x 50 x 50 mm (a 35 mm tall part and a 45 mm low step, 20 mm high);
- over the front half of the step (y < 25 mm) a wedge rising from the step's end to 45 mm at the wall;
- a cylinder stub (radius 9 mm, 22 mm high) standing off-centre on the tall part's top.
No non-identity rotation maps it onto itself (the wedge covers only half the depth, the stub is off-centre), so
its pose is unambiguous from the shape alone; the texture removes any doubt.

Texture (why it looks like this): a heatmap network learns a keypoint fastest when the image patch around it is
unique and high-contrast. Every planar face gets its own atlas tile with a distinct saturated base colour, a
checkerboard in a darker shade of it (many strong corners), a face-specific off-centre marker and a dark border
(creases stay visible under any lighting), so the corners that farthest-point sampling tends to pick each show
a different combination of colours.

The OBJ is written by hand with fixed number formatting (trimesh's exporter adds a header with its version).
"""

from __future__ import annotations

import argparse
import colorsys
import io
import json
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from keyloc.pixels import MM_PER_M, intrinsics

SEED = 2026
NAME = "default_object"
TILE = 128  # px per face tile
ATLAS_COLS = 4
ATLAS_ROWS = 4
MARGIN = 6  # px inside each tile kept away from the UV border (mipmaps must not bleed between tiles)
CYL_SEGMENTS = 32

# dimensions, metres (before centring)
LX, LY, LZ = 0.080, 0.050, 0.050  # block
X_WALL = 0.035  # tall part x in [0, X_WALL], step x in [X_WALL, LX]
Z_STEP = 0.020  # step height
Z_WEDGE = 0.045  # wedge height at the wall
Y_WEDGE = 0.025  # the wedge covers y in [0, Y_WEDGE]
CYL_C = (0.017, 0.033)  # stub centre (x, y) on the top face
CYL_R = 0.009
CYL_H = 0.022

DEFAULT_CAMERA = {  # RealSense D4xx colour stream class, 640x480
    "K": intrinsics(615.0, 615.0, 319.5, 239.5).tolist(),
    "width": 640,
    "height": 480,
    "dist": [],
}


def _faces_planar() -> list[tuple[str, list[tuple[float, float, float]]]]:
    """The planar faces as (name, polygon corners counter-clockwise seen from outside), before centring."""
    a = [
        (0, 0),
        (LX, 0),
        (LX, Z_STEP),
        (X_WALL, Z_WEDGE),
        (X_WALL, LZ),
        (0, LZ),
    ]  # profile at y in [0, Y_WEDGE]
    b = [
        (0, 0),
        (LX, 0),
        (LX, Z_STEP),
        (X_WALL, Z_STEP),
        (X_WALL, LZ),
        (0, LZ),
    ]  # profile at y in [Y_WEDGE, LY]
    wedge = [(X_WALL, Z_STEP), (LX, Z_STEP), (X_WALL, Z_WEDGE)]
    return [
        # front (y = 0) faces -y: seen from -y, x to the right and z up is counter-clockwise in (x, z)
        ("front", [(x, 0.0, z) for x, z in a]),
        ("back", [(x, LY, z) for x, z in reversed(b)]),
        ("wedge_side", [(x, Y_WEDGE, z) for x, z in reversed(wedge)]),
        ("bottom", [(0, 0, 0), (0, LY, 0), (LX, LY, 0), (LX, 0, 0)]),
        ("rear", [(0, 0, 0), (0, 0, LZ), (0, LY, LZ), (0, LY, 0)]),
        ("top", [(0, 0, LZ), (X_WALL, 0, LZ), (X_WALL, LY, LZ), (0, LY, LZ)]),
        ("end", [(LX, 0, 0), (LX, LY, 0), (LX, LY, Z_STEP), (LX, 0, Z_STEP)]),
        ("slope", [(LX, 0, Z_STEP), (LX, Y_WEDGE, Z_STEP), (X_WALL, Y_WEDGE, Z_WEDGE), (X_WALL, 0, Z_WEDGE)]),
        ("step", [(X_WALL, Y_WEDGE, Z_STEP), (LX, Y_WEDGE, Z_STEP), (LX, LY, Z_STEP), (X_WALL, LY, Z_STEP)]),
        (
            "wall",
            [
                (X_WALL, 0, Z_WEDGE),
                (X_WALL, Y_WEDGE, Z_WEDGE),
                (X_WALL, Y_WEDGE, Z_STEP),
                (X_WALL, LY, Z_STEP),
                (X_WALL, LY, LZ),
                (X_WALL, 0, LZ),
            ],
        ),
    ]


def _triangulate(poly: np.ndarray) -> list[tuple[int, int, int]]:
    """Ear clipping of a simple planar polygon given counter-clockwise about its normal (Newell's method)."""
    n = np.zeros(3)
    for i in range(len(poly)):
        p, q = poly[i], poly[(i + 1) % len(poly)]
        n += np.cross(p, q)
    idx = list(range(len(poly)))
    tris = []
    while len(idx) > 3:
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            p0, p1, p2 = poly[i0], poly[i1], poly[i2]
            if np.dot(np.cross(p1 - p0, p2 - p1), n) <= 1e-15:
                continue  # reflex or collinear corner
            inside = False
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                q = poly[j]
                c0 = np.dot(np.cross(p1 - p0, q - p0), n)
                c1 = np.dot(np.cross(p2 - p1, q - p1), n)
                c2 = np.dot(np.cross(p0 - p2, q - p2), n)
                if c0 >= 0 and c1 >= 0 and c2 >= 0:
                    inside = True
                    break
            if not inside:
                tris.append((i0, i1, i2))
                idx.pop(k)
                break
        else:
            raise ValueError("ear clipping failed: polygon is not simple")
    tris.append(tuple(idx))
    return tris


def _tile_uv(tile: int, st: np.ndarray) -> np.ndarray:
    """Map face coordinates st in [0, 1]^2 into atlas tile `tile` (OBJ v runs bottom to top)."""
    col, row = tile % ATLAS_COLS, tile // ATLAS_COLS
    w, h = ATLAS_COLS * TILE, ATLAS_ROWS * TILE
    px = col * TILE + MARGIN + st[:, 0] * (TILE - 2 * MARGIN)
    py = row * TILE + MARGIN + (1.0 - st[:, 1]) * (TILE - 2 * MARGIN)  # image row, top to bottom
    return np.column_stack([px / w, 1.0 - py / h])


def build_geometry() -> dict:
    """Vertices (metres, centred on the bounding box), UVs, triangles (v and vt indices) and face tile names."""
    verts: list[np.ndarray] = []
    uvs: list[np.ndarray] = []
    tris: list[tuple[int, int, int]] = []
    tiles: list[str] = []

    def add(points: np.ndarray, st: np.ndarray, faces, name: str) -> None:
        base = sum(len(v) for v in verts)
        verts.append(points)
        uvs.append(_tile_uv(len(tiles), st))
        tris.extend((base + a, base + b, base + c) for a, b, c in faces)
        tiles.append(name)

    for name, poly in _faces_planar():
        p = np.asarray(poly, np.float64)
        n = np.zeros(3)
        for i in range(len(p)):
            n += np.cross(p[i], p[(i + 1) % len(p)])
        n /= np.linalg.norm(n)
        # in-plane axes: e1 along the polygon's first edge, e2 = n x e1 (right-handed, so the texture is not mirrored)
        e1 = p[1] - p[0]
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        st = np.column_stack([(p - p[0]) @ e1, (p - p[0]) @ e2])
        st = (st - st.min(0)) / (st.max(0) - st.min(0))
        add(p, st, _triangulate(p), name)

    # cylinder stub: side (own tile, u around, v up) and top cap (own tile); it stands on the top face, no bottom
    ang = 2 * np.pi * np.arange(CYL_SEGMENTS + 1) / CYL_SEGMENTS
    cx, cy = CYL_C
    ring = np.column_stack([cx + CYL_R * np.cos(ang), cy + CYL_R * np.sin(ang)])
    side = np.vstack(
        [
            np.column_stack([ring, np.full(len(ring), LZ)]),
            np.column_stack([ring, np.full(len(ring), LZ + CYL_H)]),
        ]
    )
    s = ang / (2 * np.pi)
    side_st = np.column_stack([np.concatenate([s, s]), np.concatenate([np.zeros(len(s)), np.ones(len(s))])])
    m = CYL_SEGMENTS + 1
    side_faces = []
    for i in range(CYL_SEGMENTS):
        side_faces += [(i, i + 1, m + i + 1), (i, m + i + 1, m + i)]
    add(side, side_st, side_faces, "stub_side")
    cap = np.vstack([[cx, cy, LZ + CYL_H], np.column_stack([ring[:-1], np.full(CYL_SEGMENTS, LZ + CYL_H)])])
    cap_st = np.vstack([[0.5, 0.5], 0.5 + 0.5 * np.column_stack([np.cos(ang[:-1]), np.sin(ang[:-1])])])
    cap_faces = [(0, 1 + i, 1 + (i + 1) % CYL_SEGMENTS) for i in range(CYL_SEGMENTS)]
    add(cap, cap_st, cap_faces, "stub_top")

    v = np.vstack(verts)
    lo, hi = v.min(0), v.max(0)
    v = v - (lo + hi) / 2  # origin at the bounding-box centre
    return {"vertices": v, "uv": np.vstack(uvs), "triangles": np.asarray(tris, np.int64), "tiles": tiles}


def _palette(n: int, rng: np.random.Generator) -> list[tuple[int, int, int]]:
    """n saturated, well-separated hues (golden-ratio steps from a seeded start), RGB 0-255."""
    h0 = float(rng.random())
    out = []
    for i in range(n):
        h = (h0 + i * 0.618033988749895) % 1.0
        v = 0.95 if i % 2 == 0 else 0.75
        r, g, b = colorsys.hsv_to_rgb(h, 0.85, v)
        out.append((int(round(r * 255)), int(round(g * 255)), int(round(b * 255))))
    return out


def build_texture(tiles: list[str], seed: int) -> np.ndarray:
    """The RGB atlas: per tile a base colour, a darker checkerboard, an off-centre marker and a dark border."""
    rng = np.random.default_rng(seed)
    img = np.full((ATLAS_ROWS * TILE, ATLAS_COLS * TILE, 3), 40, np.uint8)
    colours = _palette(len(tiles), rng)
    for k, _name in enumerate(tiles):
        col, row = k % ATLAS_COLS, k // ATLAS_COLS
        x0, y0 = col * TILE, row * TILE
        base = np.array(colours[k], np.int32)
        dark = (base * 0.45).astype(np.int32)
        t = img[y0 : y0 + TILE, x0 : x0 + TILE]
        t[:] = base
        cells = int(rng.integers(3, 6))  # a face-specific checker frequency
        edges = np.linspace(MARGIN, TILE - MARGIN, cells + 1).round().astype(int)
        for i in range(cells):
            for j in range(cells):
                if (i + j) % 2:
                    t[edges[i] : edges[i + 1], edges[j] : edges[j + 1]] = dark
        # marker: white or black, a disc, square or triangle, at a seeded off-centre spot
        mc = (255, 255, 255) if k % 2 == 0 else (15, 15, 15)
        r = int(rng.integers(14, 22))
        cxm = int(rng.integers(MARGIN + r, TILE - MARGIN - r))
        cym = int(rng.integers(MARGIN + r, TILE - MARGIN - r))
        shape = k % 3
        if shape == 0:
            cv2.circle(t, (cxm, cym), r, mc, -1, lineType=cv2.LINE_8)
        elif shape == 1:
            cv2.rectangle(t, (cxm - r, cym - r), (cxm + r, cym + r), mc, -1, lineType=cv2.LINE_8)
        else:
            pts = np.array([[cxm, cym - r], [cxm + r, cym + r], [cxm - r, cym + r]], np.int32)
            cv2.fillPoly(t, [pts], mc, lineType=cv2.LINE_8)
        cv2.rectangle(
            t, (MARGIN, MARGIN), (TILE - 1 - MARGIN, TILE - 1 - MARGIN), (20, 20, 20), 2, cv2.LINE_8
        )
    return img


def obj_text(geom: dict, mtl_name: str) -> str:
    lines = [
        "# keyloc default object (stepped block), made by scripts/make_default_object.py; units: metres",
        f"mtllib {mtl_name}",
        "o default_object",
    ]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in geom["vertices"]]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in geom["uv"]]
    lines += ["usemtl keyloc_default", "s off"]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in geom["triangles"]]
    return "\n".join(lines) + "\n"


def mtl_text(png_name: str) -> str:
    return (
        "# keyloc default object material\n"
        "newmtl keyloc_default\n"
        "Ka 1.000000 1.000000 1.000000\n"
        "Kd 1.000000 1.000000 1.000000\n"
        "Ks 0.000000 0.000000 0.000000\n"
        "Ns 1.000000\n"
        "d 1.000000\n"
        "illum 1\n"
        f"map_Kd {png_name}\n"
    )


def license_text(seed: int, geom: dict) -> str:
    v = geom["vertices"]
    size = v.max(0) - v.min(0)
    return (
        "keyloc default object (stepped block): default_object.obj, default_object.mtl, default_object.png\n"
        "\n"
        "Provenance: made by the keyloc project, procedurally, by scripts/make_default_object.py "
        f"(seed {seed}).\n"
        "Nothing in these files comes from another source. Regenerate them with:\n"
        "    python scripts/make_default_object.py\n"
        "\n"
        f"Units: metres. Size: {size[0] * MM_PER_M:.1f} x {size[1] * MM_PER_M:.1f} x {size[2] * MM_PER_M:.1f} mm "
        f"(bounding box), {len(v)} vertices, {len(geom['triangles'])} triangles.\n"
        "\n"
        "Licence: CC0 1.0 Universal (public domain dedication).\n"
        "To the extent possible under law, the keyloc authors have waived all copyright and related or\n"
        "neighbouring rights to these files. https://creativecommons.org/publicdomain/zero/1.0/\n"
    )


def png_bytes(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img, "RGB").save(buf, format="PNG", optimize=False, compress_level=9)
    return buf.getvalue()


def make(out: str | Path, seed: int = SEED) -> dict[str, Path]:
    """Write the object and the default camera under `out`; return {kind: path} of what was written."""
    out = Path(out)
    obj_dir = out / NAME
    obj_dir.mkdir(parents=True, exist_ok=True)
    geom = build_geometry()
    tex = build_texture(geom["tiles"], seed)
    files = {
        "obj": (obj_dir / f"{NAME}.obj", obj_text(geom, f"{NAME}.mtl").encode()),
        "mtl": (obj_dir / f"{NAME}.mtl", mtl_text(f"{NAME}.png").encode()),
        "png": (obj_dir / f"{NAME}.png", png_bytes(tex)),
        "license": (obj_dir / "LICENSE", license_text(seed, geom).encode()),
        "camera": (out / "default_camera.json", (json.dumps(DEFAULT_CAMERA, indent=2) + "\n").encode()),
    }
    for path, data in files.values():
        path.write_bytes(data)
    return {k: p for k, (p, _) in files.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "keyloc" / "assets"))
    ap.add_argument("--seed", type=int, default=SEED)
    args = ap.parse_args(argv)
    for path in make(args.out, args.seed).values():
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
