"""keyloc generate --mesh M --keypoints kp.json -n N --out DIR [--seed S] [--workers W]

Renders a domain-randomized BOP dataset (plus keyloc's keypoint extension) with a progress bar. A killed run
resumes when the same command is run again; a larger -n extends the dataset.

--out must be a new or empty folder, or this same dataset (to resume or extend it); a file, a non-empty folder
that holds no keyloc dataset, and a folder inside another dataset are refused. A mesh whose diameter is outside
1 mm - 20 m (almost always: wrong --units) is refused unless --force. Errors are one line, exit code 2.
"""

from __future__ import annotations

import sys

from clients import args as cli


def add_parser(subparsers) -> None:
    summary = "render a randomized BOP dataset with exact keypoint ground truth"
    p = cli.add_command(subparsers, "generate", summary, __doc__)
    p.add_argument("--mesh", required=True, help="CAD model (.obj .ply .glb .gltf .stl)")
    p.add_argument("--keypoints", required=True, help="keypoint-set file (keyloc.keypoints JSON)")
    p.add_argument("-n", type=int, required=True, help="number of frames")
    cli.add_out(p, "dataset folder (created; resumed if it holds this dataset)")
    cli.add_seed(p)
    p.add_argument("--workers", type=int, default=1, help="render processes (1 = this process)")
    cli.add_units(p, "mesh units")
    cli.add_force(p)
    p.add_argument(
        "--config", default=None, help="JSON file with RandomizationConfig fields (see docs/guide/control.md)"
    )
    p.add_argument(
        "--backgrounds", default=None, help="folder of background photos (mixed with procedural backgrounds)"
    )
    cli.add_frame_size(p)
    p.add_argument("--split", default="train")
    p.add_argument("--antialias", action="store_true", help="4x MSAA for the RGB (ground truth stays exact)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from keyloc.control.generate import set_thread_env

    set_thread_env()
    from keyloc.control.generate import GenerateError, generate

    try:
        cfg = cli.randomization_config(args)
        job, keywords = cli.render_job(args)
        summary = generate(
            *job, config=cfg, split=args.split, antialias=args.antialias, force_size=args.force, **keywords
        )
    except (GenerateError, ValueError, OSError) as e:
        print(f"keyloc generate: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print(
        f"wrote {summary['n_frames']} frames to {summary['out']} "
        f"({summary['rendered']} rendered now at {summary['frames_per_s']:.2f} frames/s)"
    )
    return 0


main = cli.command_main("generate", __name__)
