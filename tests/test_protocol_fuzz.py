"""Malformed messages against live services: every one gets a well-formed error reply and the server lives on.

Each template carries the error code and field that PROTOCOL.md (sections 2-5) gives for it, written here by
hand; the reply must name exactly those. Local decode is used only to show that the templates reach every reject
branch of decode_request. Beside the templates, byte-level mutations of valid messages (bit flips, byte
substitutions, insertions, deletions, truncations in the header or a buffer frame) must each get either the
correct echo of what was sent or a well-formed error with one of the codes and fields the document lists.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import random
import re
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


def _cases(rng: random.Random) -> list[tuple[str, list[bytes], tuple[str, str]]]:
    """One malformed message per entry: (label, frames, (code, field) that PROTOCOL.md gives for it)."""
    i = rng.randrange(10**9)
    rid = f"fz-{i}"
    desc = lambda **d: {"name": "a", "dtype": "float64", "shape": [2, 2], **d}  # noqa: E731
    f64 = np.zeros(4).tobytes()
    c = [
        ("random bytes header", [rng.randbytes(rng.randrange(1, 200))], ("bad_request", "header")),
        ("not utf8", [b"\xff\xfe" + rng.randbytes(10)], ("bad_request", "header")),
        ("broken json", [_header(id=rid)[: rng.randrange(1, 40)]], ("bad_request", "header")),
        ("json array", [b"[1, 2, 3]"], ("bad_request", "header")),
        ("json number", [str(rng.random()).encode()], ("bad_request", "header")),
        (
            "nan in args",
            [_header(id=rid).replace(b'"args": {}', b'"args": {"x": NaN}')],
            ("bad_request", "header"),
        ),
        (
            "infinity",
            [_header(id=rid).replace(b'"args": {}', b'"args": {"x": -Infinity}')],
            ("bad_request", "header"),
        ),
        (
            "no version",
            [json.dumps({"op": "echo", "id": f"{rid}-{next(_ids)}"}).encode()],
            ("bad_request", "v"),
        ),
        ("version string", [_header(id=rid, v="1")], ("bad_request", "v")),
        ("wrong version", [_header(id=rid, v=rng.choice([0, 2, 99, -1]))], ("version_mismatch", "v")),
        ("no op", [json.dumps({"v": 1, "id": f"{rid}-{next(_ids)}"}).encode()], ("bad_request", "op")),
        ("op not string", [_header(id=rid, op=rng.choice([1, None, [], {}]))], ("bad_request", "op")),
        ("empty op", [_header(id=rid, op="")], ("bad_request", "op")),
        ("id missing", [json.dumps({"v": 1, "op": "echo"}).encode()], ("bad_request", "id")),
        ("id not string", [_header(id=rng.choice([1, None, ["a"]]))], ("bad_request", "id")),
        ("id too long", [_header(id="x" * 200 + str(next(_ids)))], ("bad_request", "id")),
        ("unknown key", [_header(id=rid, width=640)], ("bad_request", "width")),
        ("reserved key in request", [_header(id=rid, ok=True)], ("bad_request", "ok")),
        ("args not object", [_header(id=rid, args=[1, 2])], ("bad_request", "args")),
        ("buffers not list", [_header(id=rid, buffers={"a": 1})], ("bad_request", "buffers")),
        ("missing buffer frame", [_header(id=rid, buffers=[desc()])], ("bad_request", "buffers")),
        ("extra buffer frame", [_header(id=rid), f64], ("bad_request", "buffers")),
        ("entry not object", [_header(id=rid, buffers=["a"]), f64], ("bad_request", "buffers[0]")),
        (
            "entry unknown key",
            [_header(id=rid, buffers=[desc(order="F")]), f64],
            ("bad_request", "buffers[0]"),
        ),
        (
            "entry no name",
            [_header(id=rid, buffers=[{"dtype": "uint8", "shape": [1]}]), b"\x00"],
            ("bad_request", "buffers[0].name"),
        ),
        (
            "duplicate name",
            [_header(id=rid, buffers=[desc(), desc()]), f64, f64],
            ("bad_request", "buffers[1].name"),
        ),
        (
            "bad dtype",
            [_header(id=rid, buffers=[desc(dtype=rng.choice(["object", "float16", "<f8", "O"]))]), f64],
            ("bad_request", "buffers[0].dtype"),
        ),
        (
            "negative dim",
            [_header(id=rid, buffers=[desc(shape=[-1, 4])]), f64],
            ("bad_request", "buffers[0].shape"),
        ),
        (
            "shape not ints",
            [_header(id=rid, buffers=[desc(shape=[2.0, 2])]), f64],
            ("bad_request", "buffers[0].shape"),
        ),
        (
            "too many dims",
            [_header(id=rid, buffers=[desc(shape=[1] * 9)]), f64],
            ("bad_request", "buffers[0].shape"),
        ),
        (
            "lying shape (short)",
            [_header(id=rid, buffers=[desc()]), f64[: rng.randrange(0, 32)]],
            ("bad_request", "buffers[0].shape"),
        ),
        (
            "lying shape (long)",
            [_header(id=rid, buffers=[desc()]), f64 + rng.randbytes(rng.randrange(1, 16))],
            ("bad_request", "buffers[0].shape"),
        ),
        (
            "too many elements",
            [_header(id=rid, buffers=[desc(dtype="bool", shape=[2**15, 2**14])]), b"\x00"],
            ("too_large", "buffers[0].shape"),
        ),
        (
            "buffer over 64 MiB",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[64 * 2**20 + 1])]), b"\x00"],
            ("too_large", "buffers[0].shape"),
        ),
        (
            "total over 256 MiB",
            [
                _header(
                    id=rid, buffers=[desc(name=f"b{k}", dtype="uint8", shape=[60 * 2**20]) for k in range(5)]
                ),
                *[b"\x00"] * 5,
            ],
            ("too_large", "buffers"),
        ),
        (
            "bool not 0/1",
            [_header(id=rid, buffers=[desc(dtype="bool", shape=[4])]), b"\x00\x01\x02\x01"],
            ("bad_request", "buffers[0]"),
        ),
        (
            "bad encoding",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8, 3], encoding="gif")]), b"GIF8"],
            ("bad_request", "buffers[0].encoding"),
        ),
        (
            "image not uint8",
            [_header(id=rid, buffers=[desc(dtype="uint16", shape=[8, 8, 3], encoding="png")]), SMALL_PNG],
            ("bad_request", "buffers[0].shape"),
        ),
        (
            "image 2-d shape",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8], encoding="png")]), SMALL_PNG],
            ("bad_request", "buffers[0].shape"),
        ),
        (
            "png garbage",
            [
                _header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8, 3], encoding="png")]),
                rng.randbytes(40),
            ],
            ("bad_request", "buffers[0]"),
        ),
        (
            "jpeg garbage",
            [
                _header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8, 3], encoding="jpeg")]),
                b"\xff\xd8\x00" + rng.randbytes(30),  # no 0xFF after SOI: a corrupt marker stream
            ],
            ("bad_request", "buffers[0]"),
        ),
        (
            "png bomb, small declared",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8, 3], encoding="png")]), BOMB],
            ("bad_request", "buffers[0].shape"),
        ),
        (
            "png bomb, honest declared",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[5000, 5000, 3], encoding="png")]), BOMB],
            ("too_large", "buffers[0].shape"),
        ),
        (
            "png shape lies",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 9, 3], encoding="png")]), SMALL_PNG],
            ("bad_request", "buffers[0].shape"),
        ),
        (
            "jpeg shape lies",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[9, 8, 3], encoding="jpeg")]), SMALL_JPEG],
            ("bad_request", "buffers[0].shape"),
        ),
        (
            "png truncated body",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[8, 8, 3], encoding="png")]), SMALL_PNG[:40]],
            ("bad_request", "buffers[0]"),
        ),
        ("too many frames", [_header(id=rid), *[b"x"] * 64], ("too_large", "buffers")),
        ("header over 64 KiB", [_header(id=rid, args={"pad": "x" * (65 * 1024)})], ("too_large", "header")),
        ("unknown op", [_header(id=rid, op="explode")], ("unknown_op", "op")),
        (
            "zero and 2**63 dimensions",
            [_header(id=rid, buffers=[desc(dtype="uint8", shape=[2**63, 0])]), b""],
            ("too_large", "buffers[0].shape"),
        ),
        (
            "2**64 and zero dimensions",
            [_header(id=rid, buffers=[desc(shape=[0, 2**64])]), b""],
            ("too_large", "buffers[0].shape"),
        ),
        ("version 1.0", [_header(id=rid, v=1.0)], ("bad_request", "v")),
        ("version true", [_header(id=rid, v=True)], ("bad_request", "v")),
        ("lone surrogate in id", [_header(id="fz-\ud800")], ("bad_request", "header")),
    ]
    return c


def _branch(frames: list[bytes]) -> str | None:
    """The reject branch local decode takes (for the coverage check only; never the expected reply)."""
    try:
        E.decode_request(frames)
    except OpError as e:
        return getattr(e, "branch", None)
    return None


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
            for label, frames, (code, field) in cases:
                reply = _send(sock, frames)
                assert reply.ok is False, label
                err = reply.error
                assert (err["code"], err["field"]) == (code, field), label
                assert err["code"] in ERROR_CODES and err["message"], label
                branch = _branch(frames)
                if branch is not None:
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


# ------------------------------------------------------------------------------------ byte-level mutation

# PROTOCOL.md section 5: the fields a decode error may name (besides an unknown top-level key).
DECODE_FIELD = re.compile(r"^(header|v|op|id|args|buffers(\[\d+\](\.(name|dtype|shape|encoding))?)?)$")
DECODE_CODES = {"bad_request", "too_large", "version_mismatch", "unknown_op"}


def _templates() -> list[list[bytes]]:
    """Valid requests (as frames) to mutate."""
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    valid = [
        E.encode_request("echo", "mt", {"note": "x"}, {"a": rng.standard_normal((3, 4))}),
        E.encode_request("echo", "mt", {}, {"image": E.Image(image, "png")}),
        E.encode_request(
            "echo",
            "mt",
            {},
            {"m": np.array([1, 0, 1, 1, 0], bool), "u": np.arange(6, dtype=np.uint16).reshape(2, 3)},
        ),
        E.encode_request("echo", "mt", {}, {"j": E.Image(image, "jpeg")}),
        E.encode_request("ping", "mt", {}),
    ]
    return [[bytes(f) for f in frames] for frames in valid]


def _mutate(rng: random.Random, frames: list[bytes], n: int) -> list[bytes]:
    frames = list(frames)
    for _ in range(n):
        k = 0 if len(frames) == 1 or rng.random() < 0.6 else rng.randrange(1, len(frames))
        b = bytearray(frames[k])
        pos = rng.randrange(len(b)) if b else 0
        kind = rng.randrange(6)
        if kind == 0 and b:  # flip one bit
            b[pos] ^= 1 << rng.randrange(8)
        elif kind == 1 and b:  # substitute a byte (often a JSON-significant one)
            b[pos] = rng.choice(b'{}[]",:0123456789-.eE \\\x00\xff')
        elif kind == 2:  # insert bytes
            b[pos:pos] = rng.randbytes(rng.randrange(1, 6))
        elif kind == 3 and b:  # delete a range
            del b[pos : pos + rng.randrange(1, 8)]
        elif kind == 4:  # truncate
            del b[pos:]
        elif b:  # duplicate a range
            b[pos:pos] = b[pos : pos + rng.randrange(1, 8)]
        frames[k] = bytes(b)
    return frames


def _parsed_header(frame: bytes) -> dict | None:
    try:
        h = json.loads(frame.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    return h if isinstance(h, dict) else None


@pytest.mark.parametrize("service", ["scene_service", "nn_service"])
def test_byte_mutations_of_valid_messages_get_their_echo_or_a_documented_error(service, request):
    endpoint = request.getfixturevalue(service)
    rng = random.Random(99)
    templates = _templates()
    sock = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    seen = {"ok": 0, "error": 0}
    try:
        for n in range(800):
            frames = [bytes(f) for f in rng.choice(templates)]
            # a fresh id per message (the reply memory would answer a repeat); the mutation may break it again
            frames[0] = frames[0].replace(b'"id":"mt"', f'"id":"mt-{n}"'.encode())
            frames = _mutate(rng, frames, rng.choice((1, 1, 2, 3)))
            sock.send_multipart(frames)
            assert sock.poll(10_000), f"mutation {n}: no reply, the server stopped answering"
            reply = E.decode_reply(sock.recv_multipart())  # well-formed, or this raises
            header = _parsed_header(frames[0])
            if reply.ok:
                seen["ok"] += 1
                assert header is not None and reply.header["id"] == header["id"]
                if header["op"] == "echo":
                    assert reply.header["buffers"] == header.get("buffers", [])
                    assert [bytes(b) for _, b in reply.raw] == frames[1:]
                    assert reply.result["sha256"] == {
                        d["name"]: hashlib.sha256(f).hexdigest()
                        for d, f in zip(header["buffers"], frames[1:])
                    }
                else:
                    assert header["op"] == "ping" and reply.result["pong"] is True
                continue
            seen["error"] += 1
            err = reply.error
            assert err["code"] in DECODE_CODES, (n, err)
            extra_keys = set(header or {}) - {"v", "op", "id", "args", "buffers"}
            assert DECODE_FIELD.match(err["field"] or "") or err["field"] in extra_keys, (n, err)
            assert err["message"] and "\n" not in err["message"], (n, err)
    finally:
        sock.close(0)
    assert seen["ok"] > 20 and seen["error"] > 400, seen  # both outcomes were really exercised
    _ping_ok(endpoint)
