"""Malformed messages against live services: every one gets a well-formed error reply and the server lives on.

Each message is also decoded locally; the reply's code and field must be the ones that local decode gives, and
the set of reject branches reached must cover every branch of decode_request.
"""

from __future__ import annotations

import itertools
import json
import random
import struct
import zlib

import numpy as np
import pytest
import zmq

from protocol import envelope as E
from protocol.errors import ERROR_CODES, OpError

_ids = itertools.count()


def _header(**kw) -> bytes:
    # Every message needs its own id: a repeated id is answered from the server's reply memory.
    rid = kw.pop("id", "fz")
    if isinstance(rid, str) and rid.startswith("fz"):
        rid = f"{rid}-{next(_ids)}"
    h = {"v": 1, "op": "echo", "id": rid, "args": {}, "buffers": []}
    h.update(kw)
    return json.dumps(h).encode()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    )


def _png_bomb(w: int, h: int) -> bytes:
    """A valid PNG of w x h black RGB pixels: tiny on the wire, huge once decoded."""
    raw = zlib.compress(b"\x00" * ((3 * w + 1) * h), 9)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", raw) + _png_chunk(b"IEND", b"")
    )


BOMB = _png_bomb(5000, 5000)  # 75 MB decoded, about 75 KB sent
SMALL_PNG = E.encode_image(E.Image(np.full((8, 8, 3), 200, np.uint8)))
SMALL_JPEG = E.encode_image(E.Image(np.full((8, 8, 3), 200, np.uint8), "jpeg"))


def _cases(rng: random.Random) -> list[tuple[str, list[bytes]]]:
    """One malformed message per entry: (label, frames)."""
    i = rng.randrange(10**9)
    rid = f"fz-{i}"
    desc = lambda **d: {"name": "a", "dtype": "float64", "shape": [2, 2], **d}  # noqa: E731
    f64 = np.zeros(4).tobytes()
    c = [
        ("random bytes header", [rng.randbytes(rng.randrange(1, 200))]),
        ("not utf8", [b"\xff\xfe" + rng.randbytes(10)]),
        ("broken json", [_header(id=rid)[: rng.randrange(1, 40)]]),
        ("json array", [b"[1, 2, 3]"]),
        ("json number", [str(rng.random()).encode()]),
        ("nan in args", [_header(id=rid).replace(b'"args": {}', b'"args": {"x": NaN}')]),
        ("infinity", [_header(id=rid).replace(b'"args": {}', b'"args": {"x": -Infinity}')]),
        ("no version", [json.dumps({"op": "echo", "id": f"{rid}-{next(_ids)}"}).encode()]),
        ("version string", [_header(id=rid, v="1")]),
        ("wrong version", [_header(id=rid, v=rng.choice([0, 2, 99, -1]))]),
        ("no op", [json.dumps({"v": 1, "id": f"{rid}-{next(_ids)}"}).encode()]),
        ("op not string", [_header(id=rid, op=rng.choice([1, None, [], {}]))]),
        ("empty op", [_header(id=rid, op="")]),
        ("id missing", [json.dumps({"v": 1, "op": "echo"}).encode()]),
        ("id not string", [_header(id=rng.choice([1, None, ["a"]]))]),
        ("id too long", [_header(id="x" * 200 + str(next(_ids)))]),
        ("unknown key", [_header(id=rid, width=640)]),
        ("reserved key in request", [_header(id=rid, ok=True)]),
        ("args not object", [_header(id=rid, args=[1, 2])]),
        ("buffers not list", [_header(id=rid, buffers={"a": 1})]),
        ("missing buffer frame", [_header(id=rid, buffers=[desc()])]),
        ("extra buffer frame", [_header(id=rid), f64]),
        ("entry not object", [_header(id=rid, buffers=["a"]), f64]),
        ("entry unknown key", [_header(id=rid, buffers=[desc(order="F")]), f64]),
        ("entry no name", [_header(id=rid, buffers=[{"dtype": "uint8", "shape": [1]}]), b"\x00"]),
        ("duplicate name", [_header(id=rid, buffers=[desc(), desc()]), f64, f64]),
        (
            "bad dtype",
            [_header(id=rid, buffers=[desc(dtype=rng.choice(["object", "float16", "<f8", "O"]))]), f64],
        ),
        ("negative dim", [_header(id=rid, buffers=[desc(shape=[-1, 4])]), f64]),
        ("shape not ints", [_header(id=rid, buffers=[desc(shape=[2.0, 2])]), f64]),
        ("too many dims", [_header(id=rid, buffers=[desc(shape=[1] * 9)]), f64]),
        ("lying shape (short)", [_header(id=rid, buffers=[desc()]), f64[: rng.randrange(0, 32)]]),
        (
            "lying shape (long)",
            [_header(id=rid, buffers=[desc()]), f64 + rng.randbytes(rng.randrange(1, 16))],
        ),
        ("too many elements", [_header(id=rid, buffers=[desc(dtype="bool", shape=[2**15, 2**14])]), b"\x00"]),
        (
            "buffer over 64 MiB",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[64 * 2**20 + 1])]), b"\x00"],
        ),
        (
            "total over 256 MiB",
            [
                _header(
                    id=rid, buffers=[desc(name=f"b{k}", dtype="uint8", shape=[60 * 2**20]) for k in range(5)]
                ),
                *[b"\x00"] * 5,
            ],
        ),
        ("bool not 0/1", [_header(id=rid, buffers=[desc(dtype="bool", shape=[4])]), b"\x00\x01\x02\x01"]),
        (
            "bad encoding",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8, 3], encoding="gif")]), b"GIF8"],
        ),
        (
            "image not uint8",
            [_header(id=rid, buffers=[desc(dtype="uint16", shape=[8, 8, 3], encoding="png")]), SMALL_PNG],
        ),
        (
            "image 2-d shape",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8], encoding="png")]), SMALL_PNG],
        ),
        (
            "png garbage",
            [
                _header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8, 3], encoding="png")]),
                rng.randbytes(40),
            ],
        ),
        (
            "jpeg garbage",
            [
                _header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8, 3], encoding="jpeg")]),
                b"\xff\xd8" + rng.randbytes(30),
            ],
        ),
        (
            "png bomb, small declared",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8, 3], encoding="png")]), BOMB],
        ),
        (
            "png bomb, honest declared",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[5000, 5000, 3], encoding="png")]), BOMB],
        ),
        (
            "png shape lies",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 9, 3], encoding="png")]), SMALL_PNG],
        ),
        (
            "jpeg shape lies",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[9, 8, 3], encoding="jpeg")]), SMALL_JPEG],
        ),
        (
            "png truncated body",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8, 3], encoding="png")]), SMALL_PNG[:40]],
        ),
        ("too many frames", [_header(id=rid), *[b"x"] * 64]),
        ("header over 64 KiB", [_header(id=rid, args={"pad": "x" * (65 * 1024)})]),
        ("unknown op", [_header(id=rid, op="explode")]),
    ]
    return c


def _expected(frames: list[bytes]) -> tuple[str | None, str | None, str | None]:
    """What local decode says of a message: (code, field, branch); (None, None, None) when it decodes."""
    try:
        E.decode_request(frames)
    except OpError as e:
        return e.code, e.field, getattr(e, "branch", None)
    return None, None, None


def _send(sock: zmq.Socket, frames: list[bytes], timeout_ms: int = 10000) -> E.Message:
    sock.send_multipart(frames)
    assert sock.poll(timeout_ms), "no reply: the server stopped answering"
    reply = sock.recv_multipart()
    return E.decode_reply(reply)  # must be well-formed


def _ping_ok(endpoint: str) -> None:
    from protocol.client import Client

    with Client(endpoint) as c:
        assert c.ping(timeout_s=5)["pong"] is True


@pytest.mark.parametrize("service", ["scene_service", "nn_service"])
def test_a_thousand_malformed_messages_each_get_an_error_and_the_server_lives(service, request):
    endpoint = request.getfixturevalue(service)
    rng = random.Random(1234)
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    branches: set[str] = set()
    sent = 0
    try:
        while sent < 1050:
            cases = _cases(rng)
            rng.shuffle(cases)
            for label, frames in cases:
                code, field, branch = _expected(frames)
                reply = _send(sock, frames)
                assert reply.ok is False, label
                err = reply.error
                assert err["code"] in ERROR_CODES and err["message"], label
                if code is None:  # decodes, fails in dispatch (unknown op)
                    assert err["code"] == "unknown_op", label
                else:
                    assert (err["code"], err["field"]) == (code, field), label
                    branches.add(branch)
                sent += 1
            _ping_ok(endpoint)
    finally:
        sock.close(0)
    # The empty message cannot be sent through REQ; a DEALER sends only the delimiter.
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(endpoint)
    dealer.send_multipart([b""])
    assert dealer.poll(5000)
    empty_reply = E.decode_reply(dealer.recv_multipart()[1:])
    dealer.close(0)
    assert empty_reply.error["code"] == "bad_request"
    branches.add(E.DecodeBranch.NO_FRAMES)
    missing = E.DecodeBranch.all() - branches - {E.DecodeBranch.REPLY_FIELDS}
    assert not missing, f"reject branches never reached: {sorted(missing)}"
    _ping_ok(endpoint)


def test_reply_decode_rejects_a_reply_without_ok():
    with pytest.raises(OpError) as e:
        E.decode_reply([json.dumps({"v": 1, "op": "x", "id": "1", "result": {}}).encode()])
    assert e.value.branch == E.DecodeBranch.REPLY_FIELDS
