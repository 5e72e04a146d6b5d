"""PROTOCOL.md agrees with the code: the op table, and a section for every op the services serve."""

from __future__ import annotations

import re

import numpy as np
import pytest

from protocol.ops import OPS
from tests.conftest import REPO

DOC = (REPO / "PROTOCOL.md").read_text()
ROWS = {
    m.group(1): m.groups()[1:]
    for m in re.finditer(r"^\| `(\w+)` \| (\S+) \| (yes|no) \| (yes|no) \| ([\d.]+) s \|$", DOC, re.M)
}


def test_op_table_lists_every_op_with_its_flags_and_deadline():
    assert set(ROWS) == set(OPS)
    for name, info in OPS.items():
        service, idem, long, timeout = ROWS[name]
        assert service == ("both" if info.service == "*" else info.service), name
        assert (idem == "yes", long == "yes", float(timeout)) == (
            info.idempotent,
            info.long,
            info.timeout_s,
        ), name


@pytest.mark.parametrize("build", ["scene_server.service", "nn_server.service"])
def test_every_served_op_has_a_section(build):
    import importlib

    svc = importlib.import_module(build).build_service()
    for name in svc.ops:
        assert re.search(rf"^### `{name}`", DOC, re.M), f"PROTOCOL.md has no section for {name}"


def test_op_section_headings_agree_with_the_op_table():
    heads = re.findall(r"^### `(\w+)` \((\w+); (idempotent|not idempotent); (long|short) op, default deadline ([\d.]+) s\)$",
                       DOC, re.M)  # fmt: skip
    assert {h[0] for h in heads} == set(OPS) - {"ping", "info", "echo"}
    for name, service, idem, long, timeout in heads:
        info = OPS[name]
        assert (service, idem == "idempotent", long == "long", float(timeout)) == (
            info.service,
            info.idempotent,
            info.long,
            info.timeout_s,
        ), name


# ------------------------------------------------------------------------------------------------ the text
# Each test below reads a statement of PROTOCOL.md and checks it against a real service or the real decoder.


def _section(title: str) -> str:
    """The text of PROTOCOL.md from the heading that starts with `title` to the next heading of any level."""
    m = re.search(rf"^#+ {re.escape(title)}.*?\n(.*?)(?=^#+ )", DOC, re.S | re.M)
    assert m, f"PROTOCOL.md has no section {title!r}"
    return m.group(1)


@pytest.fixture(scope="module")
def unit_box(tmp_path_factory, scene_service):
    """A 10 cm cube loaded into the shared scene service: (mesh_id, client)."""
    import trimesh

    from protocol.client import Client

    path = tmp_path_factory.mktemp("doc") / "box.ply"
    trimesh.creation.box(extents=(0.1, 0.1, 0.1)).export(path)
    c = Client(scene_service)
    mesh_id = c.call("load_mesh", {"path": str(path), "units": "m"})[0]["mesh_id"]
    yield mesh_id, c
    c.close()


K_DOC = [[128.0, 0.0, 9.5], [0.0, 128.0, 9.5], [0.0, 0.0, 1.0]]  # binary-exact: u = 128 x / z + 9.5
POSE_DOC = {"R": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], "t": [0.0, 0.0, 1.0]}


def test_raycast_list_form_gives_null_face_for_a_miss(unit_box):
    mesh_id, c = unit_box
    assert "each a list of N (null entries for misses)" in _section("`raycast`")
    r = c.call("raycast", {"mesh_id": mesh_id, "K": K_DOC, **POSE_DOC, "uv": [[9.5, 9.5], [0.0, 0.0]]})[0]
    assert r["hit"] == [True, False]
    assert isinstance(r["face"][0], int) and r["face"][1] is None
    assert r["xyz"][1] is None and r["normal"][1] is None and r["z"][1] is None


def test_project_outside_begins_half_a_pixel_beyond_the_edge_centres_and_behind_is_null_uv_with_its_z(
    scene_service,
):
    from protocol.client import Client

    text = " ".join(_section("`project`").split())
    assert "u < -0.5 or u ≥ width - 0.5, or v < -0.5 or v ≥ height - 0.5" in text
    assert "`uv` null (NaN in the buffer form) and `z` its camera depth (zero or negative)" in text
    # with z = 1: u = 128 x + 9.5, so x = -10/128 lands on u = -0.5 and x = 10/128 on u = 19.5 = width - 0.5
    points = [[-10 / 128, 0.0, 0.0], [10 / 128, 0.0, 0.0], [0.0, -10 / 128, 0.0], [0.0, 10 / 128, 0.0]]
    points += [[0.0, 0.0, -1.0], [0.0, 0.0, -1.5]]  # z_cam = 0 and -0.5: at and behind the camera
    with Client(scene_service) as c:
        r = c.call("project", {"K": K_DOC, **POSE_DOC, "width": 20, "height": 20, "points": points})[0]
    assert r["vis"] == [4, 0, 4, 0, 0, 0]
    assert r["uv"][0] == [-0.5, 9.5] and r["uv"][1] == [19.5, 9.5]
    assert r["uv"][4] == [None, None] and r["uv"][5] == [None, None]
    assert r["z"][4:] == [0.0, -0.5]


INFO_COMMON_KEYS = {"service", "version", "protocol_versions", "ops", "uptime_s", "pid", "busy", "limits"}


def test_info_names_the_keys_each_service_adds(service_factory):
    from protocol.client import Client

    text = " ".join(_section("`info`").split())
    m = re.search(
        r"scene_server adds (.*?)\. nn_server adds (.*?)\. Its `model` object has the keys (.*?)\.", text
    )
    assert m, "the info section must say which keys each service adds"
    doc_scene, doc_nn, doc_model = (set(re.findall(r"`(\w+)`", g)) for g in m.groups())
    with Client(service_factory("scene_server").endpoint) as c:
        assert set(c.call("info")[0]) - INFO_COMMON_KEYS == doc_scene
    with Client(service_factory("nn_server").endpoint) as c:
        info = c.call("info")[0]
        assert set(info) - INFO_COMMON_KEYS == doc_nn and info["model"] is None
        config = {
            "model_config": {"name": "hourglass", "num_keypoints": 2},
            "input": {"height": 32, "width": 32},
        }
        c.call("load", {"config": config}, timeout_s=120)
        assert set(c.call("info")[0]["model"]) == doc_model


def test_no_op_is_said_to_take_R_as_a_buffer():
    text = " ".join(_section("6. Conventions").split())
    assert "[3,3] buffer" not in text and "(or a float64" not in text
    assert "R a row-major 3x3 nested list of numbers in `args`" in text


def test_every_decode_check_in_the_table_gives_the_code_and_field_it_lists():
    """Section 5's decode table, row by row, against the real decoder (one example message per row)."""
    import json

    from protocol import envelope as E
    from protocol.errors import OpError

    rows = re.findall(r"^\| (\d+) \| (.*?) \| `(\w+)` \| `?([^|`]*?)`? \|$", _section("5. Errors"), re.M)
    assert [int(r[0]) for r in rows] == list(range(1, len(rows) + 1)) and len(rows) >= 25

    def h(**kw):
        d = {"v": 1, "op": "echo", "id": "d", "args": {}, "buffers": []}
        d.update(kw)
        return json.dumps(d).encode()

    u8 = {"name": "a", "dtype": "uint8", "shape": [2]}
    png = E.encode_image(E.Image(np.zeros((8, 8, 3), np.uint8)))
    img = {"name": "a", "encoding": "png", "dtype": "uint8", "shape": [8, 8, 3]}
    examples = [
        [],
        [h(), *[b""] * 64],
        [h(args={"p": "x" * 70000})],
        [b"\xff"],
        [b"{"],
        [b"[]"],
        [b'{"v": 1, "op": "echo", "id": "\\ud800"}'],
        [h(v="1")],
        [h(v=2)],
        [h(op="")],
        [h(id="")],
        [h(width=1)],
        [h(args=[])],
        [h(buffers={})],
        [h(buffers=[u8])],
        [h(buffers=[{**u8, "order": "C"}]), b"\x00\x00"],
        [h(buffers=[u8, u8]), b"\x00\x00", b"\x00\x00"],
        [h(buffers=[{**u8, "dtype": "float16"}]), b"\x00\x00"],
        [h(buffers=[{**u8, "shape": [2.0]}]), b"\x00\x00"],
        [h(buffers=[{**u8, "encoding": "gif"}]), b"\x00\x00"],
        [h(buffers=[{**img, "shape": [8, 8]}]), png],
        [h(buffers=[{**u8, "shape": [2**63, 0]}]), b""],
        [h(buffers=[{**u8, "shape": [2**26 + 1]}]), b""],
        [h(buffers=[{**u8, "name": f"b{k}", "shape": [2**26]} for k in range(5)]), *[b""] * 5],
        [h(buffers=[u8]), b"\x00"],
        [h(buffers=[{**u8, "dtype": "bool"}]), b"\x00\x02"],
        [h(buffers=[img]), b"not a png at all, not at all, no....."],
        [h(buffers=[{**img, "shape": [8, 9, 3]}]), png],
        [h(buffers=[img]), png[:40]],
    ]
    assert len(examples) == len(rows)
    for (num, check, code, field), frames in zip(rows, examples):
        with pytest.raises(OpError) as e:
            E.decode_request(frames)
        want_field = field.replace("buffers[i]", "buffers[1]" if num == "17" else "buffers[0]")
        if want_field == "the key":
            want_field = "width"
        assert (e.value.code, e.value.field) == (code, want_field), f"row {num}: {check}"
