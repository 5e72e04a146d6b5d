"""PROTOCOL.md agrees with the code: the op table, and a section for every op the services serve."""

from __future__ import annotations

import re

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
