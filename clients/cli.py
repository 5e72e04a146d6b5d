"""The `keyloc` command line. Each subcommand lives in clients/cmd_<name>.py, in the thesis's flow order:
Generate (seed, annotate), Control (generate, stream, train), Convert (predict, evaluate), and the demo."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from protocol import keyloc_version

COMMANDS = (
    "seed", "annotate", "symmetry", "generate", "pool", "stream", "train", "export", "predict", "evaluate", "score",
    "demo",
)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="keyloc",
        description="CAD model + calibrated camera -> keypoint pose estimator with calibrated uncertainty.",
    )
    p.add_argument("--version", action="version", version=f"keyloc {keyloc_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        module = f"clients.cmd_{name}"
        if importlib.util.find_spec(module) is None:
            continue
        importlib.import_module(module).add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
