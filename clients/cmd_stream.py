"""keyloc stream --mesh M --keypoints kp.json --out model.pt [--frames N | --minutes M]
                [--scene EP [EP ...] | --workers W] [--nn EP] [--kind view|frame]

Trains the NN service from what scene services render: each scene service asks the NN service for frame indices,
renders them and sends them (the client renders nothing). --kind view (default) trains the two-stage estimator
(localiser + crop keypoint network) on object views that the NN service composites onto new backgrounds;
--kind frame trains a single network (--nn-config) on full randomized frames. With --scene the running scene
services at those endpoints feed it (any number, on any hosts that can reach --nn); without it, --workers scene
services are started on loopback. One live progress line, a checkpoint every --save-every seconds and at the
end, and a loss-curve PNG beside it. If model.pt exists, training resumes from it. A scene service that dies is
reported and the others go on; an NN service that dies ends the run within 10 s, saying how to resume.
"""

from __future__ import annotations

import sys

from clients import args as cli


def add_parser(subparsers) -> None:
    summary = "train live from what the scene services render (lease, train_frame)"
    p = cli.add_command(subparsers, "stream", summary, __doc__)
    p.add_argument("--mesh", required=True)
    p.add_argument("--keypoints", required=True)
    cli.add_out(p, "checkpoint path (resumed from if it exists)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--frames", type=int, help="frames to render and send")
    g.add_argument("--minutes", type=float, help="training budget in minutes")
    p.add_argument(
        "--kind", choices=("view", "frame"), default="view", help="view: two-stage (default); frame"
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="scene services to start when --scene is not given (0: only services started with KEYLOC_FEED, "
        "e.g. docker compose's scaled scene service)",
    )
    p.add_argument(
        "--job-mesh",
        default=None,
        help="the mesh path as the scene services see it, when it differs (containers: /data/...)",
    )
    cli.add_seed(p)
    cli.add_units(p)
    p.add_argument("--config", default=None, help="JSON file with RandomizationConfig fields")
    p.add_argument("--backgrounds", default=None, help="folder of background photos")
    cli.add_frame_size(p)
    p.add_argument("--mix", default=None, help="--kind frame: keyloc dataset whose frames are mixed in")
    p.add_argument("--mix-fraction", type=float, default=0.0, help="fraction of frames taken from --mix")
    p.add_argument(
        "--nn-config",
        default=None,
        help="--kind frame: JSON file with the single network's model_config, input, heatmap, train and stream "
        "settings (PROTOCOL.md, load)",
    )
    p.add_argument(
        "--two-stage",
        default=None,
        help="--kind view: JSON file with TwoStageConfig fields (docs/guide/nn.md)",
    )
    p.add_argument("--save-every", type=float, default=300.0, help="seconds between checkpoints")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--scene", nargs="+", default=None, help="endpoints of running scene services")
    cli.add_endpoints(p, scene=False)
    p.add_argument(
        "--nn-for-scene",
        default=None,
        help="the NN endpoint as the scene services reach it (default: --nn; e.g. tcp://trainer-host:5556)",
    )
    p.set_defaults(func=run)


def run(args) -> int:
    from keyloc.control.generate import set_thread_env

    set_thread_env()
    from clients.stream import StreamError, options_from_args, stream
    from keyloc.control.generate import GenerateError

    try:
        cfg = cli.randomization_config(args, mix_backgrounds=args.kind == "frame")
        summary = stream(options_from_args(args, cfg))
    except (StreamError, GenerateError, ValueError, FileNotFoundError) as e:
        print(f"keyloc stream: error: {e}", file=sys.stderr)
        return 3
    print(
        f"wrote {summary['out']} (checkpoint) and {summary['loss_png']} (loss curve); "
        f"{summary['frames_sent']} frames from {len(summary['workers'])} scene service(s) "
        f"at {summary['frames_per_s']:.2f} frames/s"
    )
    return 0


main = cli.command_main("stream", __name__)
