"""The golden frames in PROTOCOL.md are what keyloc encodes, and what a live service answers, byte for byte."""

from __future__ import annotations

import re

import numpy as np
import pytest
import zmq

from protocol import envelope as E
from tests.conftest import REPO

DOC = (REPO / "PROTOCOL.md").read_text()


def _golden(name: str) -> str:
    m = re.search(rf"<!-- golden:{name} -->\n```\n(.*?)\n```", DOC, re.S)
    assert m, f"PROTOCOL.md lacks the golden block {name}"
    return m.group(1)


REQ_HEADER = _golden("request-header").encode()
REQ_BUFFER = bytes.fromhex(_golden("request-buffer"))
REPLY_HEADER = _golden("reply-header").encode()


def test_golden_request_decodes_as_the_text_says():
    msg = E.decode_request([REQ_HEADER, REQ_BUFFER])
    assert (msg.op, msg.id, msg.args) == ("echo", "golden-1", {})
    assert msg.buffers["a"].dtype == np.float64
    assert msg.buffers["a"].tolist() == [[1.0, 2.0], [3.0, -0.5]]
    assert f"frame 0 ({len(REQ_HEADER)} bytes" in DOC


def test_keyloc_encodes_exactly_the_golden_request():
    frames = E.encode_request("echo", "golden-1", {}, {"a": np.array([[1.0, 2.0], [3.0, -0.5]])})
    assert [bytes(f) for f in frames] == [REQ_HEADER, REQ_BUFFER]


@pytest.mark.parametrize("service", ["scene_service", "nn_service"])
def test_live_service_answers_the_golden_reply_byte_for_byte(service, request):
    endpoint = request.getfixturevalue(service)
    sock = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    try:
        # a fresh id: the service may remember "golden-1" from another test
        header = REQ_HEADER.replace(b"golden-1", f"golden-{service}".encode())
        sock.send_multipart([header, REQ_BUFFER])
        assert sock.poll(5000)
        reply = sock.recv_multipart()
    finally:
        sock.close(0)
    assert reply == [REPLY_HEADER.replace(b"golden-1", f"golden-{service}".encode()), REQ_BUFFER]
