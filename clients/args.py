"""Argument helpers shared by the `keyloc` subcommands (clients/cmd_<name>.py): the subcommand's parser, the
argument blocks that several commands declare alike, and the `python -m clients.cmd_<name>` entry point."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

SCENE_HELP = "scene_server endpoint (default: start one on loopback)"
NN_HELP = "nn_server endpoint (default: start one on loopback)"
FORCE_HELP = "accept a mesh whose diameter is outside 1 mm - 20 m (refused by default: wrong units)"
MC_HELP = "MC-dropout passes t (1 = deterministic; default 20, 1 for resnet_reg)"
REFINE_HELP = (
    "two-stage models: crop again at the box of the first pose and solve again (default: the model's)"
)


def add_command(subparsers, name: str, help: str, doc: str | None) -> argparse.ArgumentParser:
    """The parser of subcommand `name`: `help` is its line in `keyloc --help`, `doc` (the module docstring) its
    description, printed as written."""
    return subparsers.add_parser(
        name, help=help, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )


def add_out(p: argparse.ArgumentParser, help: str) -> None:
    """--out (required): what the command writes."""
    p.add_argument("--out", required=True, help=help)


def add_seed(p: argparse.ArgumentParser) -> None:
    """--seed S (default 0)."""
    p.add_argument("--seed", type=int, default=0)


def add_units(p: argparse.ArgumentParser, help: str | None = None) -> None:
    """--units auto|m|cm|mm (default auto): the mesh file's units. The choices are keyloc.mesh.UNITS (listed
    here so that building a parser does not import trimesh; tests/test_units_cm.py checks they agree)."""
    default_help = (
        "the mesh file's units (default auto: glTF is m; an .obj whose header comment names a unit, e.g. "
        "'# units: cm', is read in it; otherwise a diameter above 10 file units means mm, else m)"
    )
    p.add_argument("--units", choices=("auto", "m", "cm", "mm"), default="auto", help=help or default_help)


def add_force(p: argparse.ArgumentParser, help: str = FORCE_HELP) -> None:
    """--force: accept a mesh whose size is implausible for its units."""
    p.add_argument("--force", action="store_true", help=help)


def add_overwrite(p: argparse.ArgumentParser, what: str) -> None:
    """--overwrite: replace an existing --out (docs/formats.md: nothing is overwritten silently)."""
    p.add_argument(
        "--overwrite", action="store_true", help=f"replace an existing {what} (refused by default)"
    )


def refuse_existing_out(command: str, out: str | Path, overwrite: bool) -> bool:
    """True (after one line on stderr) when --out exists, is not an empty folder and --overwrite is not given."""
    out = Path(out)
    taken = out.exists() and not (out.is_dir() and not any(out.iterdir()))
    if taken and not overwrite:
        print(f"keyloc {command}: --out {out} exists; pass --overwrite to replace it", file=sys.stderr)
        return True
    return False


def add_frame_size(p: argparse.ArgumentParser) -> None:
    """--width and --height (px; default: the randomization config's)."""
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)


def add_mc(p: argparse.ArgumentParser) -> None:
    """--mc T: the number of MC-dropout passes (default: the model's)."""
    p.add_argument("--mc", type=int, default=None, help=MC_HELP)


def add_refine(p: argparse.ArgumentParser) -> None:
    """--refine (default None: the model's own setting)."""
    p.add_argument("--refine", action="store_true", default=None, help=REFINE_HELP)


def add_endpoints(p: argparse.ArgumentParser, scene: bool = True, nn: bool = True) -> None:
    """--scene and/or --nn: the endpoint of a running service; where one is not given the command starts it."""
    if scene:
        p.add_argument("--scene", default=None, help=SCENE_HELP)
    if nn:
        p.add_argument("--nn", default=None, help=NN_HELP)


def render_job(args: argparse.Namespace) -> tuple[tuple, dict]:
    """What `keyloc generate` and `keyloc pool` hand their renderer from their common flags: the positional
    (mesh, keypoints, n, out) and the seed, units, workers and progress keywords."""
    positional = (args.mesh, args.keypoints, args.n, args.out)
    keywords = {
        "seed": args.seed,
        "units": args.units,
        "workers": args.workers,
        "progress": not args.no_progress,
    }
    return positional, keywords


def randomization_config(args: argparse.Namespace, mix_backgrounds: bool = True):
    """The RandomizationConfig of --config (keyloc.control.generate.config_from_file) with --width and --height,
    and, where mix_backgrounds, the --backgrounds photos mixed with the procedural backgrounds."""
    import os

    from keyloc.control.generate import config_from_file

    overrides = {"width": args.width, "height": args.height}
    if args.backgrounds and mix_backgrounds:
        overrides.update(background_mode="mixed", background_dir=os.path.abspath(args.backgrounds))
    return config_from_file(args.config, **overrides)


def command_main(name: str, module: str) -> Callable[[list[str] | None], int]:
    """main(argv=None) of `python -m clients.cmd_<name> ...` = `keyloc <name> ...`. Called with the module's
    __name__: when that is "__main__" (the module was run), it runs main() at once and exits with its status."""

    def main(argv: list[str] | None = None) -> int:
        from clients.cli import main as keyloc_main

        return keyloc_main([name, *(sys.argv[1:] if argv is None else argv)])

    main.__doc__ = f"`python -m clients.cmd_{name} ...` = `keyloc {name} ...`."
    if module == "__main__":
        raise SystemExit(main())
    return main
