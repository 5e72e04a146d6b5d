"""Each convention has one home: a test fails when one of them is written a second time.

The owners (README "Conventions"): keyloc/pixels.py (the on-image rule, the visibility codes, MM_PER_M, the K
builder), keyloc/decode.py (the decoder names), keyloc/render/gl.py (PYOPENGL_PLATFORM). The patterns are the
shapes the copies had before the structure step (issue 26); tests/ and third_party/ are not scanned.
"""

from __future__ import annotations

import re
import subprocess

import pytest

from tests.conftest import REPO

RULES = {
    # (pattern, the one file allowed to hold it, what a copy should use instead)
    "half-pixel range check": (
        r"[<>]=?\s*-\s*0\.5\b(?!\s*[*/])|[<>]=?\s*\(?\s*\w+(\.\w+)*\s*-\s*0\.5\b(?!\s*[*/])",
        "keyloc/pixels.py",
        "keyloc.pixels.on_image",
    ),
    "visibility constants": (
        r"\bVIS_[A-Z_]+\s*(,\s*VIS_[A-Z_]+\s*)*=|\{\s*0\s*:\s*[\"']outside",
        "keyloc/pixels.py",
        "keyloc.pixels.Vis",
    ),
    "the 1000 mm/m factor": (
        r"[*/]\s*1000(\.0)?\b|\b1000(\.0)?\s*\*|MM_PER_M\s*=",
        "keyloc/pixels.py",
        "keyloc.pixels.MM_PER_M",
    ),
    "K literals": (
        r"\[\[.+?\]\s*,\s*\[\s*0(\.0)?\s*,.+?\]\s*,\s*\[\s*0(\.0)?\s*,\s*0(\.0)?\s*,\s*1(\.0)?\s*\]\s*\]",
        "keyloc/pixels.py",
        "keyloc.pixels.intrinsics",
    ),
    "decoder name lists": (
        r"[\"']dark[\"']\s*,\s*[\"']local[\"']|[\"']local[\"']\s*,\s*[\"']softargmax[\"']",
        "keyloc/decode.py",
        "keyloc.decode.DECODERS",
    ),
    "PYOPENGL_PLATFORM outside its owner": (
        r"PYOPENGL_PLATFORM",
        "keyloc/render/gl.py",
        "keyloc.render.gl (select_platform, default_platform)",
    ),
}


def _sources() -> dict[str, list[str]]:
    out = subprocess.run(["git", "ls-files", "*.py"], cwd=REPO, capture_output=True, text=True, check=True)
    files = [f for f in out.stdout.split() if not f.startswith(("tests/", "third_party/"))]
    return {f: (REPO / f).read_text().splitlines() for f in files if (REPO / f).exists()}


SOURCES = _sources()


def _code(line: str) -> str:
    """The line without its comment (a convention quoted in a comment or docstring is not a copy of it)."""
    return line.split("#", 1)[0]


def offenders(pattern: str, owner: str) -> list[str]:
    rx = re.compile(pattern)
    found = []
    for f, lines in SOURCES.items():
        if f == owner:
            continue
        in_doc = False
        for i, line in enumerate(lines, 1):
            stripped = line.strip()
            quotes = stripped.count('"""') + stripped.count("'''")
            if in_doc or stripped.startswith(('"""', "'''")):
                if quotes == 1 or (in_doc and quotes == 0):
                    in_doc = not in_doc if quotes == 1 else in_doc
                continue
            if rx.search(_code(line)):
                found.append(f"{f}:{i}: {stripped}")
    return found


@pytest.mark.parametrize("rule", list(RULES))
def test_convention_has_one_home(rule):
    pattern, owner, instead = RULES[rule]
    assert re.search(pattern, (REPO / owner).read_text()) or rule.startswith("PYOPENGL"), (
        f"the owner {owner} no longer holds the {rule}: update RULES"
    )
    found = offenders(pattern, owner)
    assert not found, f"{rule} written outside {owner} (use {instead}):\n" + "\n".join(found)


def test_the_patterns_catch_the_copies_they_were_written_for():
    # the shapes of the copies removed by the structure step, one per rule
    copies = {
        "half-pixel range check": "inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5)",
        "visibility constants": "VIS_OUTSIDE, VIS_OCCLUDED, VIS_SELF_OCCLUDED, VIS_VISIBLE = 0, 1, 2, 3",
        "the 1000 mm/m factor, again": "diameter = float(info['diameter']) / 1000.0",
        "the 1000 mm/m factor": 't = np.asarray(g["cam_t_m2c"], np.float64).reshape(3) / 1000.0',
        "K literals": 'K = np.array([[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]], np.float64)',
        "decoder name lists": 'DECODERS = ("dark", "local", "softargmax")',
        "PYOPENGL_PLATFORM outside its owner": 'os.environ.setdefault("PYOPENGL_PLATFORM", "egl")',
    }
    for rule, line in copies.items():
        assert re.search(RULES[rule.removesuffix(", again")][0], line), rule
    # and not the look-alikes that are no copy: a rotation about z, milliseconds, the frames per scene folder
    assert not re.search(RULES["K literals"][0], "np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])")
    assert not re.search(RULES["the 1000 mm/m factor"][0], "FRAMES_PER_SCENE = 1000")
