"""keyloc sequence --mesh M --keypoints kp.json --out DIR [-n 300] [--fps 30] [--blur N] [--config cfg.json]

Renders a time-ordered test sequence for `keyloc track` (keyloc/track/sequence.py): the object holds still for
2 s, then moves smoothly (yaw, tilt, translation); a pole crosses in front of it and a panel hides it fully for
about 10 frames. One BOP scene (split "test", scene 0, frame i = image i) with keyloc's keypoint ground truth,
plus sequence.json (the trajectory's config and fps). --blur N averages N renders over half a frame period
(motion blur). --config: RandomizationConfig fields (camera, lights, backgrounds) as for `keyloc generate`;
--sequence: SequenceConfig fields (trajectory, occluders) as JSON. Errors are one line, exit code 2.
"""

from __future__ import annotations

import json
import sys

from clients import args as cli


def add_parser(subparsers) -> None:
    summary = "render a smooth trajectory with passing occluders as a BOP scene in time order (for track)"
    p = cli.add_command(subparsers, "sequence", summary, __doc__)
    p.add_argument("--mesh", required=True, help="CAD model (.obj .ply .glb .gltf .stl)")
    p.add_argument("--keypoints", required=True, help="keypoint-set file (keyloc.keypoints JSON)")
    p.add_argument("-n", type=int, default=300, help="number of frames (default 300)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    p.add_argument("--blur", type=int, default=1, help="motion-blur samples per frame (1: none)")
    cli.add_out(p, "dataset folder (new or empty)")
    cli.add_seed(p)
    cli.add_units(p, "mesh units")
    p.add_argument("--config", default=None, help="JSON file with RandomizationConfig fields")
    p.add_argument(
        "--sequence", default=None, help="JSON file with SequenceConfig fields (replaces the default)"
    )
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses

    from keyloc.control.generate import GenerateError, config_from_file
    from keyloc.track.sequence import SequenceConfig, demo_sequence, render_sequence

    try:
        if args.sequence:
            with open(args.sequence) as f:
                seq = SequenceConfig.from_json(json.load(f))
        else:
            seq = demo_sequence(args.n, args.fps, args.blur)
        seq = dataclasses.replace(seq, look_seed=args.seed)
        rc = config_from_file(args.config)
        res = render_sequence(args.mesh, args.keypoints, args.out, seq, rc, units=args.units, progress=True)
    except (GenerateError, ValueError, OSError, TypeError) as e:
        print(f"keyloc sequence: {e}", file=sys.stderr)
        return 2
    hidden = sum(v <= 0 for v in res["visib_fract"])
    print(
        f"sequence: {res['n_frames']} frames in {res['seconds']:.1f} s ({hidden} fully hidden); wrote {res['out']}"
    )
    return 0
