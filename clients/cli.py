"""The `keyloc` command line. Each subcommand lives in clients/cmd_<name>.py, in the thesis's flow order:
Generate (seed, annotate), Control (generate, stream, train), Convert (predict, evaluate), and the demo."""

from __future__ import annotations

import argparse
import importlib
import sys

from protocol import keyloc_version

COMMANDS = (
    "seed", "annotate", "symmetry", "generate", "pool", "stream", "train", "export", "predict", "evaluate", "score",
    "demo", "sequence", "track",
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
        load_command(name).add_parser(sub)
    return p


def load_command(name: str):
    """The module of subcommand `name` (clients/cmd_<name>.py). COMMANDS is the registry: a module that is
    missing, fails to import or lacks add_parser is a broken install, so this raises ImportError naming the
    module rather than leaving the command out of the CLI unnoticed."""
    module = f"clients.cmd_{name}"
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"keyloc: subcommand {name!r}: cannot import {module}: {e}", name=module) from e
    if not callable(getattr(mod, "add_parser", None)):
        raise ImportError(f"keyloc: subcommand {name!r}: {module} has no add_parser(subparsers)", name=module)
    return mod


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
