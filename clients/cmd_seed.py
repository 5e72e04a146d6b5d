"""`keyloc seed`: propose N keypoints on a CAD model and write a keyloc.keypoints v1 file.

A mesh whose diameter is outside 1 mm - 20 m (almost always: wrong --units) is refused with exit code 2 unless
--force is given.

Runs in-process: it calls the same library the scene service's `seed` op calls (keyloc.mesh.load_mesh,
keyloc.generate.seed.seed_keypoints), so no service is started and `--scene` is not needed.

    keyloc seed --mesh M --method {random,fps,orb,sift,surf} -n N --out kp.json
                [--seed S] [--views V] [--min-spacing M] [--units m|mm|auto] [--force] [--overwrite]
    keyloc seed --mesh M --method imported --points P.json --out kp.json   # [[x, y, z], ...] in metres, or
                [--kpts3d-dataset lmo --kpts3d-obj 1]                        # the semantic-keypoints file (mm)
"""

from __future__ import annotations

import json
import sys

import numpy as np

from clients import args as cli


def add_parser(subparsers) -> None:
    summary = "propose N keypoints on a CAD model (random, fps, orb, sift, surf, imported)"
    p = cli.add_command(subparsers, "seed", summary, __doc__)
    p.add_argument("--mesh", required=True, help="mesh file (.obj, .ply, .glb/.gltf, .stl)")
    p.add_argument("--method", required=True, choices=("random", "fps", "orb", "sift", "surf", "imported"))
    p.add_argument("-n", type=int, default=12, help="number of keypoints (default 12)")
    cli.add_out(p, "keypoint-set JSON to write")
    cli.add_seed(p)
    p.add_argument("--views", type=int, default=24, help="rendered views (default 24)")
    p.add_argument("--min-spacing", type=float, default=None, help="metres (default 2%% of the diameter)")
    cli.add_units(p)
    cli.add_force(p)
    cli.add_overwrite(p, "--out file")
    p.add_argument("--points", help="imported: JSON [[x, y, z], ...] in metres, or a kpts3d file")
    p.add_argument(
        "--kpts3d-dataset", default=None, help="imported: dataset key of a kpts3d file (mm), e.g. lmo"
    )
    p.add_argument("--kpts3d-obj", type=int, default=None, help="imported: obj_id in the kpts3d file")
    p.set_defaults(func=run)


def run(args) -> int:
    from keyloc.generate.seed import (
        SeedError,
        import_keypoints,
        keypoint_spread,
        read_kpts3d_json,
        seed_keypoints,
    )
    from keyloc.keypoints import save_keypoints
    from keyloc.mesh import MeshLoadError, check_plausible_size, load_mesh

    if cli.refuse_existing_out("seed", args.out, args.overwrite):
        return 2
    try:
        lm = load_mesh(args.mesh, units=args.units)
        check_plausible_size(lm, force=args.force)
    except MeshLoadError as e:
        print(f"keyloc seed: {e}", file=sys.stderr)
        return 2
    for w in lm.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(
        f"mesh {lm.path}: {lm.n_vertices} vertices, {lm.n_faces} faces, units {lm.units_chosen}, "
        f"diameter {lm.diameter:.6g} m"
    )
    try:
        if args.method == "imported":
            if not args.points:
                print("keyloc seed: --method imported needs --points", file=sys.stderr)
                return 2
            if args.kpts3d_dataset is not None:
                pts = read_kpts3d_json(args.points, args.kpts3d_dataset, args.kpts3d_obj)
            else:
                pts = np.asarray(json.loads(open(args.points).read()), np.float64)
            ks = import_keypoints(lm, pts)
        else:
            ks = seed_keypoints(
                lm, args.method, args.n, seed=args.seed, views=args.views, min_spacing_m=args.min_spacing
            )
    except (SeedError, ValueError, KeyError, OSError) as e:
        print(f"keyloc seed: {e}", file=sys.stderr)
        return 1
    for w in ks.warnings:
        print(f"warning: {w}", file=sys.stderr)
    path = save_keypoints(ks, args.out)
    sources = sorted({k.source for k in ks.keypoints})
    print(f"wrote {path}: {len(ks.keypoints)} keypoints ({', '.join(sources)}), sha256 {ks.sha256}")
    sp = keypoint_spread(ks.xyz, lm.diameter)
    print(
        f"spread: span {sp['span_m']:.4g} m ({100 * sp['span_fraction']:.0f} % of the diameter), "
        f"RMS radius {sp['rms_radius_m']:.4g} m ({100 * sp['rms_radius_fraction']:.0f} %)"
    )
    return 0
