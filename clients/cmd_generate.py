"""keyloc generate --mesh M --keypoints kp.json -n N --out DIR [--seed S] [--workers W]

Renders a domain-randomized BOP dataset (plus keyloc's keypoint extension) with a progress bar. A killed run
resumes when the same command is run again; a larger -n extends the dataset.

--out must be a new or empty folder, or this same dataset (to resume or extend it); a file, a non-empty folder
that holds no keyloc dataset, and a folder inside another dataset are refused. A mesh whose diameter is outside
1 mm - 20 m (almost always: wrong --units) is refused unless --force. Errors are one line, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "generate",
        help="render a randomized BOP dataset with exact keypoint ground truth",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--mesh", required=True, help="CAD model (.obj .ply .glb .gltf .stl)")
    p.add_argument("--keypoints", required=True, help="keypoint-set file (keyloc.keypoints JSON)")
    p.add_argument("-n", type=int, required=True, help="number of frames")
    p.add_argument("--out", required=True, help="dataset folder (created; resumed if it holds this dataset)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="render processes (1 = this process)")
    p.add_argument("--units", choices=("auto", "m", "mm"), default="auto", help="mesh units")
    p.add_argument(
        "--force",
        action="store_true",
        help="accept a mesh whose diameter is outside 1 mm - 20 m (refused by default: wrong units)",
    )
    p.add_argument(
        "--config",
        default=None,
        help="JSON file with RandomizationConfig fields (see docs/guide/control.md)",
    )
    p.add_argument(
        "--backgrounds", default=None, help="folder of background photos (mixed with procedural backgrounds)"
    )
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--split", default="train")
    p.add_argument("--antialias", action="store_true", help="4x MSAA for the RGB (ground truth stays exact)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from keyloc.control.generate import set_thread_env

    set_thread_env()
    from keyloc.control.generate import GenerateError, config_from_file, generate

    try:
        overrides = {"width": args.width, "height": args.height}
        if args.backgrounds:
            overrides.update(background_mode="mixed", background_dir=os.path.abspath(args.backgrounds))
        cfg = config_from_file(args.config, **overrides)
        summary = generate(
            args.mesh,
            args.keypoints,
            args.n,
            args.out,
            seed=args.seed,
            workers=args.workers,
            config=cfg,
            units=args.units,
            split=args.split,
            antialias=args.antialias,
            progress=not args.no_progress,
            force_size=args.force,
        )
    except (GenerateError, ValueError, OSError) as e:
        print(f"keyloc generate: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print(
        json.dumps({k: summary[k] for k in ("out", "n_frames", "rendered", "resumed_from", "frames_per_s")})
    )
    print(
        f"wrote {summary['n_frames']} frames to {summary['out']} "
        f"({summary['rendered']} rendered now at {summary['frames_per_s']:.2f} frames/s)"
    )
    return 0


def main(argv=None) -> int:
    """`python -m clients.cmd_generate ...` = `keyloc generate ...`."""
    from clients.cli import main as keyloc_main

    return keyloc_main(["generate", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
