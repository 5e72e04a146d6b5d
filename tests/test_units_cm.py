"""Centimetre meshes (`--units cm`, and a unit named in an OBJ's header comment when `--units auto`), the
keypoint file's `scale_to_m` 0.01, and the unit warning naming the flag (keyloc/mesh.py, clients/args.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from keyloc import mesh as M
from keyloc.mesh import load_mesh

# diameter 26.9 file units: the diameter rule alone reads it as mm (10x too small)
EXTENTS_CM = (20.0, 15.0, 10.0)
DIAMETER_M = float(np.sqrt(0.2**2 + 0.15**2 + 0.1**2))


def _obj(tmp_path, header: list[str], extents=EXTENTS_CM, name: str = "part.obj", trailer: str = ""):
    body = trimesh.exchange.obj.export_obj(trimesh.creation.box(extents=extents), header=None)
    p = tmp_path / name
    p.write_text("".join(f"{h}\n" for h in header) + body + trailer)
    return p


def test_units_cm_scales_by_a_hundredth(tmp_path):
    p = _obj(tmp_path, [])
    lm = load_mesh(p, units="cm")
    assert lm.units_chosen == "cm" and lm.scale_to_m == 0.01
    assert lm.diameter == pytest.approx(DIAMETER_M, rel=1e-9)
    np.testing.assert_allclose(lm.bounds, [[-0.1, -0.075, -0.05], [0.1, 0.075, 0.05]], atol=1e-12)
    assert lm.stats()["units"] == "cm" and lm.stats()["scale_to_m"] == 0.01


@pytest.mark.parametrize(
    "line",
    ["# Units: centimeters", "# units = cm", "#UNITS cm", "# all lengths in centimetres", "# unit: CM"],
)
def test_auto_follows_a_centimetre_header_comment(tmp_path, line):
    lm = load_mesh(_obj(tmp_path, ["# exported by SomeCAD 3.1", line]))
    assert lm.units_chosen == "cm" and lm.scale_to_m == 0.01
    assert lm.diameter == pytest.approx(DIAMETER_M, rel=1e-9)
    (w,) = [w for w in lm.warnings if "auto chose" in w]
    assert "header" in w and "--units m" in w and "units='m'" not in w


def test_the_header_wins_over_the_diameter_rule_both_ways(tmp_path):
    # diameter 9.9: the rule alone says m
    small = _obj(tmp_path, ["# units: cm"], extents=(8.0, 5.0, 3.0), name="small.obj")
    assert load_mesh(small).units_chosen == "cm"
    big = _obj(tmp_path, ["# units: metres"], extents=(20.0, 15.0, 10.0), name="big.obj")  # rule says mm
    assert load_mesh(big).units_chosen == "m"
    mm = _obj(tmp_path, ["# Units: millimeters"], extents=(8.0, 5.0, 3.0), name="mm.obj")
    assert load_mesh(mm).units_chosen == "mm"


@pytest.mark.parametrize(
    "header",
    [
        [],
        ["# made with parameters 3 and diameters 4"],  # unit words inside other words
        ["# a 20 cm box"],  # an abbreviation without the word "units"
        ["# converted from millimeters to centimeters"],  # two units named: no hint
    ],
)
def test_no_or_an_ambiguous_hint_falls_back_to_the_diameter_rule(tmp_path, header):
    lm = load_mesh(_obj(tmp_path, header))
    assert lm.units_chosen == "mm" and lm.scale_to_m == 0.001
    (w,) = [w for w in lm.warnings if "auto chose" in w]
    assert "--units m" in w and "units='m'" not in w


def test_only_the_leading_comments_are_read_and_an_explicit_unit_wins(tmp_path):
    late = _obj(tmp_path, [], trailer="# units: cm\n")  # after the data: not a header
    assert load_mesh(late).units_chosen == "mm"
    p = _obj(tmp_path, ["# units: cm"], name="explicit.obj")
    assert load_mesh(p, units="mm").scale_to_m == 0.001 and load_mesh(p, units="m").scale_to_m == 1.0
    ply = tmp_path / "part.ply"  # other formats: the diameter rule only
    trimesh.creation.box(extents=EXTENTS_CM).export(ply)
    assert load_mesh(ply).units_chosen == "mm"


def test_the_unitless_warning_names_the_flag(tmp_path):
    stl = tmp_path / "part.stl"
    trimesh.creation.box(extents=EXTENTS_CM).export(stl)
    (w,) = [w for w in load_mesh(stl).warnings if "auto chose" in w]
    assert "--units m" in w and "cm" in w and "units='m'" not in w


def test_every_units_flag_takes_cm():
    import argparse

    from clients import args as cli
    from clients.cli import build_parser

    p = argparse.ArgumentParser()
    cli.add_units(p)
    assert p.parse_args(["--units", "cm"]).units == "cm"
    (units,) = [a for a in p._actions if a.dest == "units"]
    assert tuple(units.choices) == M.UNITS == ("auto", "m", "cm", "mm")
    parser = build_parser()
    seed = ["seed", "--mesh", "x.obj", "--method", "fps", "--out", "k.json", "--units", "cm"]
    assert parser.parse_args(seed).units == "cm"
    assert parser.parse_args(["symmetry", "detect", "x.obj", "--units", "cm"]).units == "cm"
    with pytest.raises(M.MeshLoadError, match="'cm'"):
        load_mesh("x.obj", units="inch")


def test_keypoint_file_stores_scale_to_m_a_hundredth_and_checks_it(tmp_path):
    from keyloc.generate.seed import import_keypoints
    from keyloc.keypoints import KeypointFileError, load_keypoints, load_model_keypoints, save_keypoints

    p = _obj(tmp_path, ["# units: cm"])
    lm = load_mesh(p)
    ks = import_keypoints(lm, np.asarray(lm.mesh.vertices[:4]))
    out = save_keypoints(ks, tmp_path / "kp.json")
    d = json.loads(out.read_text())
    assert d["units"] == "m" and d["mesh"]["scale_to_m"] == 0.01
    assert np.abs(np.asarray([k["xyz"] for k in d["keypoints"]])).max() == pytest.approx(0.1)  # metres
    load_keypoints(out, loaded=load_mesh(p, units="cm"))
    with pytest.raises(KeypointFileError, match="scale"):
        load_keypoints(out, loaded=load_mesh(p, units="mm"))
    mk = load_model_keypoints(out)
    assert M.units_of_scale(mk.scale_to_m) == "cm"
    assert M.units_of_scale(1.0) == "m" and M.units_of_scale(0.001) == "mm" and M.units_of_scale(0.5) is None


def test_size_refusal_of_a_centimetre_reading_names_the_unit(tmp_path):
    why = M.implausible_size(30.0, "cm")  # a 3000-unit file read as cm
    assert why is not None and "read as cm" in why and "read as mm" in why
    assert M.implausible_size(0.2, "cm") is None
