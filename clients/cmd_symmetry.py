"""`keyloc symmetry`: declare, check and detect the symmetries of a mesh (keyloc/generate/symmetry.py).

    keyloc symmetry detect MESH [--units auto|m|cm|mm] [--force] [--tolerance F] [--accept] [--out DECL.json]
                                [--overwrite]
    keyloc symmetry check  MESH DECL [--obj-id N] [--units auto|m|cm|mm] [--force] [--tolerance F] [--accept]
                                [--out DECL.json] [--overwrite]

detect: finds the likely symmetries (continuous axes, n-fold turns about the mesh axes and the principal axes)
and prints them on stderr, and the proposed declaration (a keyloc.symmetries sidecar) on stdout, so
`keyloc symmetry detect part.ply > part.symmetries.json` saves it. Nothing is declared until you confirm it:
--accept writes it (to --out, default the sidecar next to the mesh, part.symmetries.json); without --accept it
asks on a terminal and writes nothing otherwise. An existing file is replaced only with --overwrite.

check: measures how far each transform of a declaration (a sidecar, a keypoint-set file's `symmetries` field, a
BOP models_info.json with --obj-id or a mesh named obj_XXXXXX, or one models_info entry) moves the surface off
itself. A transform that does not map the mesh onto itself stops with exit code 2 and one line naming it and the
measured surface distance. With --accept a passing declaration is written as the mesh's sidecar (a BOP
declaration becomes keyloc's own, in metres).

Both refuse a mesh whose diameter is outside 1 mm - 20 m for its --units (almost always: wrong units) with exit
code 2 and one line, as seed, generate, pool and annotate do; --force accepts it.

Where symmetries are read: training views (the render_pool op, so keyloc pool, keyloc train --pool and the
demo, and the view feeder of keyloc stream) follow the sidecar next to the mesh (part.ply ->
part.symmetries.json), read where the scene service loads the mesh; a `symmetries` declaration in a
render_pool request replaces it. Nothing else is read for training: a keypoint-set file's `symmetries` field
and a BOP models_info.json are inputs of `keyloc symmetry check` only (with --accept it writes them as the
sidecar), and keyloc generate (full frames) reads no declaration. Scoring (keyloc evaluate, keyloc score)
takes symmetries from the dataset's models_info.json.
(docs/guide/generate.md, Symmetric objects)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from clients import args as cli


def add_parser(subparsers) -> None:
    summary = "detect, check and declare the symmetries of a mesh (sidecar JSON or BOP models_info)"
    p = cli.add_command(subparsers, "symmetry", summary, __doc__)
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("mesh", help="mesh file (.obj .ply .glb .gltf .stl)")
    cli.add_units(common)
    cli.add_force(common)
    common.add_argument(
        "--tolerance",
        type=float,
        default=None,
        help="mean surface distance after a transform, as a fraction of the diameter (default 0.0125; the 95th "
        "percentile may be 2.4 x that)",
    )
    common.add_argument("--accept", action="store_true", help="write the declaration without asking")
    common.add_argument("--out", default=None, help="declaration to write (default MESH's sidecar)")
    common.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    d = sub.add_parser("detect", parents=[common], help="propose the likely symmetries of a mesh")
    d.set_defaults(func=run_detect)
    c = sub.add_parser("check", parents=[common], help="check a declaration against its mesh")
    c.add_argument("declaration", help="sidecar, keypoint-set file, models_info.json or one entry of it")
    c.add_argument("--obj-id", type=int, default=None, help="object id in a models_info.json")
    c.set_defaults(func=run_check)


def _load(args):
    """The mesh, or None after one error line: unreadable, or a size implausible for its --units (refused as
    seed, generate, pool and annotate refuse it, unless --force; keyloc/mesh.py check_plausible_size)."""
    from keyloc.mesh import MeshLoadError, check_plausible_size, load_mesh

    try:
        lm = load_mesh(args.mesh, units=args.units)
        check_plausible_size(lm, force=args.force)
    except MeshLoadError as e:
        print(f"keyloc symmetry {args.action}: error: {e}", file=sys.stderr)
        return None
    for w in lm.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return lm


def _tolerance(args) -> float:
    from keyloc.generate.symmetry import DEFAULT_TOLERANCE

    return DEFAULT_TOLERANCE if args.tolerance is None else float(args.tolerance)


def _confirm(question: str) -> bool:
    if not sys.stdin.isatty():
        return False
    print(f"{question} [y/N] ", end="", file=sys.stderr, flush=True)
    return sys.stdin.readline().strip().lower() in ("y", "yes")


def _save(sidecar: dict, path: Path, overwrite: bool) -> bool:
    if path.exists() and not overwrite:
        print(
            f"keyloc symmetry: error: {path} exists; pass --overwrite to replace it, or --out",
            file=sys.stderr,
        )
        return False
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(sidecar, indent=1) + "\n")
    tmp.replace(path)
    print(f"wrote {path}", file=sys.stderr)
    return True


def run_detect(args) -> int:
    from keyloc.generate.symmetry import detect_symmetries, sidecar_json, sidecar_path

    lm = _load(args)
    if lm is None:
        return 2
    tol = _tolerance(args)
    det = detect_symmetries(lm.mesh, lm.diameter, tol)
    print(
        f"mesh {lm.path} (read as {lm.units_chosen}): diameter {lm.diameter:.6g} m; candidates (surface distance "
        "after the turn):",
        file=sys.stderr,
    )
    for line in det.lines():
        print(f"  {line}", file=sys.stderr)
    if det.note:
        print(f"note: {det.note}", file=sys.stderr)
    sym = det.symmetries
    if sym.empty:
        print("no symmetry found: the object is treated as asymmetric (nothing to declare)", file=sys.stderr)
        return 0
    print("proposed declaration:", file=sys.stderr)
    for line in sym.describe():
        print(f"  {line}", file=sys.stderr)
    sidecar = sidecar_json(sym, lm)
    print(json.dumps(sidecar, indent=1))
    out = Path(args.out) if args.out else sidecar_path(lm.path)
    if args.accept or _confirm(f"declare these symmetries for {lm.path} (write {out})?"):
        return 0 if _save(sidecar, out, args.overwrite) else 2
    print(f"not declared: check it, then rerun with --accept to write {out}", file=sys.stderr)
    return 0


def run_check(args) -> int:
    from keyloc.generate.symmetry import (
        SymmetryError,
        check_failure,
        check_symmetries,
        load_declaration,
        sidecar_json,
        sidecar_path,
        with_check,
    )

    lm = _load(args)
    if lm is None:
        return 2
    tol = _tolerance(args)
    try:
        sym = load_declaration(args.declaration, obj_id=args.obj_id, loaded=lm)
    except SymmetryError as e:
        print(f"keyloc symmetry check: error: {e}", file=sys.stderr)
        return 2
    if sym.empty:
        print(f"{args.declaration}: declares no symmetry for {lm.path} (an asymmetric object)")
        return 0
    res = check_symmetries(lm.mesh, sym, lm.diameter, tol, raise_on_fail=False)
    for r in res:
        print(f"  {r.line(lm.diameter)}", file=sys.stderr)
    msg = check_failure(res, lm.diameter, tol)
    if msg is not None:
        print(f"keyloc symmetry check: error: {args.declaration}: {msg}", file=sys.stderr)
        return 2
    print(f"{args.declaration}: all {len(res)} transform(s) map {lm.path} onto itself")
    if args.accept:
        sidecar = sidecar_json(with_check(sym, res, lm.diameter, tol), lm)
        return 0 if _save(sidecar, Path(args.out or sidecar_path(lm.path)), args.overwrite) else 2
    return 0
