"""`keyloc symmetry detect` and `check` refuse an implausible mesh size as seed, generate, pool and annotate do
(keyloc/mesh.py check_plausible_size): exit code 2, one line naming `--force`, nothing written; `--force` goes on."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from clients.cli import main


@pytest.fixture()
def millimetre_box(tmp_path):
    """A 100 x 60 x 40 mm box written in millimetres (a PLY carries no units): 124 m when read as metres."""
    p = tmp_path / "part.ply"
    trimesh.creation.box(extents=(100.0, 60.0, 40.0)).export(p)
    return p


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_detect_refuses_a_millimetre_mesh_read_as_metres(millimetre_box, capsys):
    rc = main(["symmetry", "detect", str(millimetre_box), "--units", "m", "--accept"])
    out = capsys.readouterr()
    assert rc == 2
    line = _one_error_line(out.err)
    assert "outside the plausible range" in line and "--force" in line and "--units" in line
    assert out.out == ""  # no declaration proposed
    assert not (millimetre_box.parent / "part.symmetries.json").exists()


def test_detect_with_force_proposes_and_writes(millimetre_box, capsys):
    rc = main(["symmetry", "detect", str(millimetre_box), "--units", "m", "--accept", "--force"])
    out = capsys.readouterr()
    assert rc == 0 and "implausible" in out.err  # still warned
    side = millimetre_box.parent / "part.symmetries.json"
    assert json.loads(side.read_text())["mesh"]["scale_to_m"] == 1.0


def test_detect_in_the_right_units_is_not_refused(millimetre_box, capsys):
    assert main(["symmetry", "detect", str(millimetre_box), "--units", "mm"]) == 0
    assert json.loads(capsys.readouterr().out)["mesh"]["scale_to_m"] == 0.001


def test_check_refuses_a_millimetre_mesh_read_as_metres(millimetre_box, tmp_path, capsys):
    decl = tmp_path / "decl.json"
    m = np.eye(4)
    m[:3, :3] = np.diag([1.0, -1.0, -1.0])
    decl.write_text(json.dumps({"units": "m", "symmetries_discrete": [m.ravel().tolist()]}))
    rc = main(["symmetry", "check", str(millimetre_box), str(decl), "--units", "m", "--accept"])
    out = capsys.readouterr()
    assert rc == 2
    line = _one_error_line(out.err)
    assert "outside the plausible range" in line and "--force" in line
    assert not (millimetre_box.parent / "part.symmetries.json").exists()
    assert main(["symmetry", "check", str(millimetre_box), str(decl), "--units", "m", "--force"]) == 0


# ------------------------------------------------------------------- where symmetries are read, said once


def _words(text: str) -> str:
    return " ".join(text.replace("**", "").split())


def test_help_and_guide_say_where_symmetries_are_read_once_as_the_code_does(tmp_path, capsys):
    import inspect

    from clients.cmd_symmetry import __doc__ as help_text
    from keyloc.generate import symmetry as S
    from tests.conftest import REPO

    where = _words(S.WHERE_READ)
    guide = _words((REPO / "docs" / "guide" / "generate.md").read_text())
    assert _words(help_text).count(where) == 1 and guide.count(where) == 1
    # neither says elsewhere that training reads the keypoint file's field (the old contradiction)
    for text in (_words(help_text), guide, _words((REPO / "docs" / "formats.md").read_text())):
        assert "or the keypoint file's `symmetries` field" not in text
        assert "which wins when both exist" not in text
    # the code: training's lookup (find_declaration, as the scene service calls it) takes the mesh only and
    # reads the sidecar next to it; a keypoint file's `symmetries` field beside it changes nothing
    assert list(inspect.signature(S.find_declaration).parameters) == ["loaded"]
    from keyloc.mesh import load_mesh

    mesh = tmp_path / "part.ply"
    trimesh.creation.box(extents=(0.08, 0.05, 0.03)).export(mesh)
    lm = load_mesh(mesh, "m")
    (tmp_path / "kp.json").write_text(
        json.dumps({"format": "keyloc.keypoints", "symmetries": {"units": "m"}})
    )
    assert S.find_declaration(lm) is None
    assert main(["symmetry", "detect", str(mesh), "--units", "m", "--accept"]) == 0
    capsys.readouterr()
    assert len(S.find_declaration(lm).discrete) == 3
