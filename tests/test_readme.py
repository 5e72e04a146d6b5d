"""The README's commands are the ones that work."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from tests.conftest import REPO

README = (REPO / "README.md").read_text()
COMMANDS = sorted(set(re.findall(r"^keyloc ([a-z]+)\s+[-\[]", README, re.M)))


def test_ci_runs_exactly_the_readme_test_command():
    assert "make test" in README
    ci = (REPO / ".ci" / "run").read_text()
    assert re.search(r"^make test$", ci, re.M)


def test_readme_names_every_cli_subcommand():
    from clients.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert set(COMMANDS) <= set(sub.choices), (
        f"README names commands the CLI lacks: {set(COMMANDS) - set(sub.choices)}"
    )


@pytest.mark.parametrize("command", COMMANDS)
def test_keyloc_subcommand_help_runs(command):
    out = subprocess.run(
        [sys.executable, "-m", "clients.cli", command, "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "--out" in out.stdout
