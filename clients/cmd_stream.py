"""keyloc stream --mesh M --keypoints kp.json --out model.pt [--frames N | --minutes M] [--workers W]

Trains the NN service live from randomized renders (train_frame), with one live progress line, a checkpoint
(every --save-every seconds and at the end) and a loss-curve PNG beside it. If model.pt exists, training resumes
from it. Without --nn, an NN service is started on loopback for the run.
"""

from __future__ import annotations

import argparse
import os
import sys


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "stream",
        help="train live from the renderer (train_frame over the socket)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--mesh", required=True)
    p.add_argument("--keypoints", required=True)
    p.add_argument("--out", required=True, help="checkpoint path (resumed from if it exists)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--frames", type=int, help="frames to send")
    g.add_argument("--minutes", type=float, help="minutes to stream")
    p.add_argument("--workers", type=int, default=1, help="scene worker processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--units", choices=("auto", "m", "mm"), default="auto")
    p.add_argument("--config", default=None, help="JSON file with RandomizationConfig fields")
    p.add_argument("--backgrounds", default=None, help="folder of background photos")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--mix", default=None, help="keyloc dataset whose frames are mixed into the stream")
    p.add_argument("--mix-fraction", type=float, default=0.0, help="fraction of frames taken from --mix")
    p.add_argument(
        "--nn-config",
        default=None,
        help="JSON file with the NN service's model_config, input, heatmap, train and stream settings "
        "(used when the stream creates the model; see PROTOCOL.md (train_frame))",
    )
    p.add_argument("--save-every", type=float, default=300.0, help="seconds between checkpoints")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--scene", default=None, help="unused (scene workers render in-process); accepted for symmetry"
    )
    p.add_argument("--nn", default=None, help="nn_server endpoint (default: start one on loopback)")
    p.set_defaults(func=run)


def run(args) -> int:
    from scene_server.control.generate import set_thread_env

    set_thread_env()
    from clients.stream import StreamError, options_from_args, stream
    from scene_server.control.generate import config_from_file

    try:
        overrides = {"width": args.width, "height": args.height}
        if args.backgrounds:
            overrides.update(background_mode="mixed", background_dir=os.path.abspath(args.backgrounds))
        cfg = config_from_file(args.config, **overrides)
        summary = stream(options_from_args(args, cfg))
    except (StreamError, ValueError, FileNotFoundError) as e:
        print(f"keyloc stream: error: {e}", file=sys.stderr)
        return 3
    print(
        f"wrote {summary['out']} (checkpoint) and {summary['loss_png']} (loss curve); "
        f"{summary['frames_sent']} frames sent at {summary['frames_per_s']:.2f} frames/s"
    )
    return 0


def main(argv=None) -> int:
    """`python -m clients.cmd_stream ...` = `keyloc stream ...`."""
    from clients.cli import main as keyloc_main

    return keyloc_main(["stream", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
