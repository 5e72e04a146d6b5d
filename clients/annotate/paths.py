"""File paths that arrive from the web page, confined to one folder (the one `keyloc annotate` started in).

A page path is accepted only when all of these hold:
- it is a non-empty string without NUL bytes or backslashes, at most 1024 characters;
- it is relative (no leading `/`, no drive letter) and has no `..` component;
- it ends in `.json`;
- resolved through every symlink (`Path.resolve`), it still lies inside the root folder, so a symlink that points
  outside is refused even though its own name looks harmless.
The one exception is the `--out` path of the command line: the user typed it, so the page may name it verbatim
(it is the default of the page's file field), wherever it lies.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

MAX_PATH_CHARS = 1024


class PathRefused(ValueError):
    """A path from the page that would leave the root folder, or is not a keypoint-file name."""


def confine(root: Path, raw: object, allowed: dict[str, Path] | None = None) -> Path:
    """The absolute path that the page's `raw` names inside `root` (resolved), or raise PathRefused.

    `allowed` maps strings that are accepted verbatim (the command line's --out) to their paths.
    """
    if not isinstance(raw, str) or not raw:
        raise PathRefused("a file path is required")
    if allowed and raw in allowed:
        return allowed[raw]
    if len(raw) > MAX_PATH_CHARS:
        raise PathRefused(f"the path is longer than {MAX_PATH_CHARS} characters")
    if "\x00" in raw or "\\" in raw:
        raise PathRefused("the path holds a NUL byte or a backslash")
    pure = PurePosixPath(raw)
    if pure.is_absolute() or (len(raw) > 1 and raw[1] == ":"):
        raise PathRefused(f"{raw!r}: absolute paths are refused; give a path relative to {root}")
    if ".." in pure.parts:
        raise PathRefused(f"{raw!r}: '..' is refused; the file must stay inside {root}")
    if pure.suffix.lower() != ".json":
        raise PathRefused(f"{raw!r}: keypoint files must end in .json")
    root = root.resolve()
    resolved = (root / pure).resolve()  # follows symlinks, also those of existing parent folders
    if not resolved.is_relative_to(root):
        raise PathRefused(f"{raw!r} resolves to {resolved}, outside {root} (a symlink?); refused")
    return resolved


def display(root: Path, path: Path) -> str:
    """How the page shows a path: relative to root when inside it, else as given."""
    try:
        return (
            os.path.relpath(path, root.resolve())
            if path.resolve().is_relative_to(root.resolve())
            else str(path)
        )
    except ValueError:
        return str(path)
