"""The project's documentation lives in the project: no file cites the retired contracts document that was never
in the repository, docs/formats.md defines what the code relies on, and its lists agree with the code."""

from __future__ import annotations

import re
import subprocess

import pytest

from tests.conftest import REPO

RETIRED = "CONTRACTS" + ".md"  # spelt in two parts so that this file does not cite it either
FORMATS = (REPO / "docs" / "formats.md").read_text()


def _tracked_files() -> list[str]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True, timeout=60
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [p for p in out.decode().split("\0") if p]


def _section(title: str) -> str:
    m = re.search(rf"^## \d+\. {re.escape(title)}.*?\n(.*?)(?=^## |\Z)", FORMATS, re.S | re.M)
    assert m, f"docs/formats.md has no section {title!r}"
    return " ".join(m.group(1).split())


def test_no_tracked_file_cites_the_retired_contracts_document():
    citing = []
    for path in _tracked_files():
        p = REPO / path
        try:
            if RETIRED in p.read_text(errors="ignore"):
                citing.append(path)
        except (IsADirectoryError, FileNotFoundError):
            continue
    assert not citing, f"these files cite {RETIRED}, which is not in the project: {citing}"


def test_formats_defines_every_format_the_project_relies_on():
    for title in (
        "Keypoint-set file",
        "Datasets",
        "Checkpoint",
        "Prior file",
        "Predict result",
        "CLI conventions",
    ):
        assert _section(title)


def test_formats_lists_the_keypoint_sources_the_reader_accepts():
    from keyloc.keypoints import SOURCES

    text = _section("Keypoint-set file")
    listed = re.search(r"`source` is one of: (.*?)\.", text).group(1)
    assert re.findall(r"`(\w+)`", listed) == list(SOURCES)


def test_formats_lists_the_checkpoint_fields_a_trainer_writes_and_the_required_ones():
    from nn_server import checkpoint as C
    from nn_server.trainer import Trainer

    text = _section("Checkpoint")
    fields = re.search(r"Fields: (.*?) - Required", text).group(1)
    # the top-level field names: the backticked words not inside a (...) group
    top = set(re.findall(r"`(\w+)`", re.sub(r"\([^()]*\)", "", fields)))
    t = Trainer({"name": "hourglass", "num_keypoints": 2, "features": 8}, None, None, None, "", None)
    assert top == set(t.checkpoint()) - {"cuda"}
    required = re.search(r"Required to load: (.*?)\.", text).group(1)
    assert re.findall(r"`(\w+)`", required) == list(C.REQUIRED)


def test_formats_lists_the_manifest_and_identity_keys_generate_writes(tmp_path):
    import json

    from _control_common import small_config, write_object

    from keyloc.control.generate import generate

    mesh, kp, _ = write_object(tmp_path / "obj")
    generate(
        mesh, kp, 1, tmp_path / "ds", config=small_config(width=64, height=48), units="m", progress=False
    )
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    text = _section("Datasets")
    keys = re.search(r"`manifest.json` keys: (.*?)\. `identity`", text).group(1)
    assert re.findall(r"`(\w+)`", keys.split("(")[0] + keys.split(")", 1)[1]) == list(manifest)
    identity = re.search(r"has the keys (.*?)\. `objects`", text).group(1)
    assert re.findall(r"`(\w+)`", identity) == list(manifest["identity"])
    objects = re.search(r"maps each obj_id to (.*?) \(the keypoint", text).group(1)
    assert re.findall(r"`(\w+)`", objects) == list(manifest["objects"]["1"])


def test_the_convert_guide_gives_predicts_mc_default():
    from nn_server.ops import MC_DEFAULT_T

    guide = " ".join((REPO / "docs" / "guide" / "convert.md").read_text().split())
    m = re.search(r"`--mc T`: MC-dropout passes \(default (\d+)", guide)
    assert m and int(m.group(1)) == MC_DEFAULT_T == 20
