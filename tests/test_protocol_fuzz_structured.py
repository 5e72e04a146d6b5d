"""Structure-aware fuzzing of both real services over real ZeroMQ sockets.

Every message has a JSON-valid header with hostile parts: buffer descriptors with zero, negative, float, string,
huge and 2**63 / 2**64 dimensions, missing or wrongly typed fields, bad encodings, buffer-frame count mismatches,
lying lengths, and hostile top-level values (v, op, id, args). The expected reply of each message comes from
`spec_expect`, a model of PROTOCOL.md sections 2-5 written in this file from the document (not from
protocol/envelope.py): the error code and field of the first rule broken, or success. Each reply is read as raw
JSON and checked against it, and the service must keep answering every message.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import random
import time
from dataclasses import dataclass, field

import numpy as np
import pytest
import zmq

# PROTOCOL.md section 3 and 4, restated
MAX_FRAMES = 64  # header included
MAX_HEADER_BYTES = 64 * 1024
MAX_ELEMENTS = 2**28
MAX_BUFFER_BYTES = 64 * 2**20
MAX_TOTAL_BYTES = 256 * 2**20
ITEMSIZE = {"uint8": 1, "uint16": 2, "int32": 4, "int64": 8, "float32": 4, "float64": 8, "bool": 1}
REQUEST_KEYS = ("v", "op", "id", "args", "buffers")
DESCRIPTOR_KEYS = {"name", "dtype", "shape", "encoding"}
MESSAGES_PER_SERVICE = 4000

GOOD_DIMS = [0, 1, 2, 3, 5, 8]
HOSTILE_DIMS = [-1, -(2**63), 1.5, 2.0, "3", None, True, False, [2], {"n": 2}]
HUGE_DIMS = [2**28, 2**28 + 1, 2**31, 2**32, 2**63 - 1, 2**63, 2**64, 10**30, 10**4000]
SPECIAL_SHAPES = [
    [2**63, 0],
    [0, 2**63],
    [2**64, 0],
    [0, 2**64],
    [2**62, 2**62, 0],
    [2**28, 0],
    [2**28 + 1, 0],
    [2**14, 2**14, 0],
    [2**14, 2**14 + 1, 0],
    [0, 0, 2**63 - 1],
    [2**32, 2**32],
    [10**4000, 10**4000, 0],  # a product with more digits than Python prints
    [1] * 8,
    [1] * 9,
    [0] * 8,
    [],
]


@dataclass
class Img:
    """An image frame and what its bytes really are: header shape, and whether it decodes."""

    data: bytes
    header_shape: tuple[int, int, int] | None  # None: no readable PNG/JPEG header
    decodes: bool


def _images() -> dict[str, list[Img]]:
    import cv2

    rng = np.random.default_rng(5)
    out: dict[str, list[Img]] = {"png": [], "jpeg": []}
    for h, w, c in [(8, 8, 3), (9, 12, 3), (8, 10, 1)]:
        a = rng.integers(0, 256, (h, w, c), dtype=np.uint8)
        png = cv2.imencode(".png", a)[1].tobytes()
        jpg = cv2.imencode(".jpg", a)[1].tobytes()
        out["png"] += [Img(png, (h, w, c), True), Img(png[:40], (h, w, c), False)]
        out["jpeg"].append(Img(jpg, (h, w, c), True))
    out["png"].append(Img(b"\x89PNG garbage" + bytes(30), None, False))
    out["jpeg"].append(Img(b"\xff\xd8\x00" + bytes(20), None, False))  # no marker after SOI
    out["jpeg"].append(Img(b"GIF89a" + bytes(20), None, False))
    return out


IMAGES = _images()


@dataclass
class Message:
    header: dict | None  # None when header_bytes is given directly
    frames: list[bytes]  # buffer frames
    images: dict[int, Img] = field(default_factory=dict)  # descriptor index -> the image sent
    label: str = ""

    def header_bytes(self) -> bytes:
        return json.dumps(self.header).encode()  # ASCII: lone surrogates travel as \\uXXXX escapes


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_unicode(s: str) -> bool:
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _has_lone_surrogate(obj) -> bool:
    if isinstance(obj, str):
        return not _is_unicode(obj)
    if isinstance(obj, dict):
        return any(_has_lone_surrogate(k) or _has_lone_surrogate(v) for k, v in obj.items())
    if isinstance(obj, list):
        return any(_has_lone_surrogate(v) for v in obj)
    return False


def spec_expect(msg: Message) -> tuple[str, str] | None:
    """(code, field) of the first rule of PROTOCOL.md section 5's decode order that `msg` breaks, or None."""
    h, bufs = msg.header, msg.frames
    if 1 + len(bufs) > MAX_FRAMES:
        return "too_large", "buffers"
    if len(msg.header_bytes()) > MAX_HEADER_BYTES:
        return "too_large", "header"
    if _has_lone_surrogate(h):
        return "bad_request", "header"
    if "v" not in h or not _is_int(h["v"]):
        return "bad_request", "v"
    if h["v"] != 1:
        return "version_mismatch", "v"
    op, id_ = h.get("op"), h.get("id")
    if not isinstance(op, str) or not 1 <= len(op) <= 64:
        return "bad_request", "op"
    if not isinstance(id_, str) or not 1 <= len(id_) <= 128:
        return "bad_request", "id"
    for key in h:
        if key not in REQUEST_KEYS:
            return "bad_request", key
    if not isinstance(h.get("args", {}), dict):
        return "bad_request", "args"
    descs = h.get("buffers", [])
    if not isinstance(descs, list):
        return "bad_request", "buffers"
    if len(descs) != len(bufs):
        return "bad_request", "buffers"
    names: set[str] = set()
    total = 0
    sizes = []
    for i, d in enumerate(descs):
        f = f"buffers[{i}]"
        if not isinstance(d, dict) or set(d) - DESCRIPTOR_KEYS:
            return "bad_request", f
        name = d.get("name")
        if not isinstance(name, str) or not 1 <= len(name) <= 64 or name in names:
            return "bad_request", f + ".name"
        names.add(name)
        dtype = d.get("dtype")
        if not isinstance(dtype, str) or dtype not in ITEMSIZE:
            return "bad_request", f + ".dtype"
        shape = d.get("shape")
        if not isinstance(shape, list) or len(shape) > 8 or not all(_is_int(s) and s >= 0 for s in shape):
            return "bad_request", f + ".shape"
        enc = d.get("encoding")
        if enc is not None:
            if enc not in ("png", "jpeg"):
                return "bad_request", f + ".encoding"
            if dtype != "uint8" or len(shape) != 3 or shape[2] not in (1, 3) or 0 in shape[:2]:
                return "bad_request", f + ".shape"
        if math.prod(max(s, 1) for s in shape) > MAX_ELEMENTS:
            return "too_large", f + ".shape"
        nbytes = math.prod(shape) * ITEMSIZE[dtype]
        if nbytes > MAX_BUFFER_BYTES:
            return "too_large", f + ".shape"
        total += nbytes
        if total > MAX_TOTAL_BYTES:
            return "too_large", "buffers"
        sizes.append(nbytes)
    for i, (d, data, nbytes) in enumerate(zip(descs, bufs, sizes)):
        f = f"buffers[{i}]"
        if d.get("encoding") is None:
            if len(data) != nbytes:
                return "bad_request", f + ".shape"
            if d["dtype"] == "bool" and any(b > 1 for b in data):
                return "bad_request", f
            continue
        img = msg.images[i]
        if img.header_shape is None:
            return "bad_request", f
        hh, ww, cc = img.header_shape
        if [hh, ww] != d["shape"][:2] or (cc == 1) != (d["shape"][2] == 1):
            return "bad_request", f + ".shape"
        if not img.decodes:
            return "bad_request", f
    return None


# ------------------------------------------------------------------------------------------ the generator


class Generator:
    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)
        self.ids = itertools.count()

    def _dims(self) -> list:
        r = self.rng
        k = r.random()
        if k < 0.25:
            return list(r.choice(SPECIAL_SHAPES))
        shape = [r.choice(GOOD_DIMS) for _ in range(r.randrange(0, 4))]
        if k < 0.75:
            pos = r.randrange(len(shape) + 1)
            shape.insert(pos, r.choice(HOSTILE_DIMS if k < 0.5 else HUGE_DIMS))
        return shape

    def _raw(self, name: str) -> tuple[dict, bytes]:
        r = self.rng
        dtype = r.choice(list(ITEMSIZE))
        shape = self._dims() if r.random() < 0.6 else [r.choice(GOOD_DIMS) for _ in range(r.randrange(0, 4))]
        d = {"name": name, "dtype": dtype, "shape": shape}
        proper = all(_is_int(s) and s >= 0 for s in shape)
        nbytes = math.prod(shape) * ITEMSIZE[dtype] if proper else -1
        if 0 <= nbytes <= 4096:
            if dtype == "bool":
                data = bytes(r.choice((0, 1)) for _ in range(nbytes))
                if nbytes and r.random() < 0.15:
                    data = data[:-1] + bytes([r.randrange(2, 256)])
            else:
                data = r.randbytes(nbytes)
        else:
            data = r.randbytes(r.randrange(0, 16))
        if r.random() < 0.1:  # a lying length
            data = data + r.randbytes(r.randrange(1, 9)) if r.random() < 0.5 or not data else data[:-1]
        return d, data

    def _image(self, name: str) -> tuple[dict, bytes, Img]:
        r = self.rng
        enc = r.choice(("png", "jpeg"))
        img = r.choice(IMAGES[enc])
        h, w, c = img.header_shape or (8, 8, 3)
        shape = [h, w, c]
        k = r.random()
        if k < 0.15:
            shape[r.randrange(2)] += r.choice((-1, 1))
        elif k < 0.25:
            shape[2] = 4 - c if c in (1, 3) else 3  # 1 <-> 3
        elif k < 0.35:
            shape = r.choice([[h, w], [0, w, c], [h, w, 4], [h, w, c, 1], [2**63, w, c]])
        d = {"name": name, "encoding": enc, "dtype": "uint8", "shape": shape}
        if r.random() < 0.1:
            d["dtype"] = r.choice(("uint16", "float32"))
        if r.random() < 0.1:
            d["encoding"] = r.choice(("PNG", "gif", "", 5, None, ["png"]))
        return d, img.data, img

    def _spoil(self, d: dict) -> None:
        """Break one descriptor field: missing, wrongly typed, or an unknown key."""
        r = self.rng
        key = r.choice(("name", "dtype", "shape", "encoding", "extra"))
        if key == "extra":
            d[r.choice(("order", "strides", "Name", "byteorder"))] = "C"
        elif r.random() < 0.3:
            d.pop(key, None)
        else:
            d[key] = r.choice(
                {
                    "name": ["", "x" * 65, 5, None, ["a"], "\ud800"],
                    "dtype": ["float16", "<f8", "object", "O", None, 3, "UINT8", "complex128"],
                    "shape": [None, 3, "2,2", {"0": 2}, [[2, 2]], [2, None]],
                    "encoding": ["PNG", "gif", "", 5, None, True],
                }[key]
            )

    def _descriptors(self) -> tuple[list, list[bytes], dict[int, Img]]:
        r = self.rng
        descs, frames, images = [], [], {}
        for i in range(r.choice((0, 1, 1, 1, 2, 2, 3))):
            name = f"b{i}"
            if r.random() < 0.3:
                d, data, img = self._image(name)
                images[i] = img
            else:
                d, data = self._raw(name)
            if r.random() < 0.15:
                self._spoil(d)
            if r.random() < 0.05 and descs:
                d["name"] = "b0"  # a duplicate (where descriptor 0 kept its name)
            if r.random() < 0.05:
                d = r.choice(["a", 3, None, [d]])  # not an object
            descs.append(d)
            frames.append(data)
        if r.random() < 0.08:  # count mismatch
            if frames and r.random() < 0.5:
                frames.pop(r.randrange(len(frames)))
            else:
                frames.append(r.randbytes(r.randrange(0, 8)))
        if r.random() < 0.01:  # more frames than the limit, each declared
            descs = [{"name": f"m{k}", "dtype": "uint8", "shape": [1]} for k in range(MAX_FRAMES)]
            frames, images = [b"\x00"] * MAX_FRAMES, {}
        return descs, frames, images

    def message(self) -> Message:
        r = self.rng
        descs, frames, images = self._descriptors()
        h: dict = {
            "v": 1,
            "op": r.choice(("echo",) * 8 + ("ping", "explode")),
            "id": f"sfz-{r.randrange(10**9)}-{next(self.ids)}",
            "args": {"k": r.randrange(100)},
            "buffers": descs,
        }
        if r.random() < 0.25:
            key = r.choice(("v", "op", "id", "args", "buffers", "drop", "extra", "pad", "surrogate"))
            if key == "drop":
                h.pop(r.choice(("v", "op", "id", "args", "buffers")))
            elif key == "extra":
                h[r.choice(("ok", "result", "error", "width", "Args", ""))] = 1
            elif key == "pad":
                h["args"] = {"pad": "x" * r.choice((60 * 1024, 65 * 1024))}
            elif key == "surrogate":
                h["args"] = {"text": r.choice(("\ud800", "a\udfffb", "\udc00\ud800"))}
            else:
                h[key] = r.choice(
                    {
                        "v": ["1", 1.0, True, False, None, 0, 2, -1, 2**64, [1], {"v": 1}],
                        "op": ["", "x" * 65, 1, None, [], {}, True, "\ud800"],
                        "id": [
                            "",
                            "x" * 129,
                            f"{next(self.ids)}".rjust(128, "x"),
                            1,
                            None,
                            ["a"],
                            True,
                            "\udc00",
                        ],
                        "args": [[1, 2], "a", 1, None, True],
                        "buffers": [{"a": 1}, "a", 1, None, True],
                    }[key]
                )
        return Message(h, frames, images)


# ------------------------------------------------------------------------------------------ the check


def _valid_str(x, n: int) -> bool:
    return isinstance(x, str) and 1 <= len(x) <= n and _is_unicode(x)


def check_reply(msg: Message, reply: list[bytes], service_ops: set[str]) -> None:
    """The reply to `msg` is well-formed and is the one spec_expect predicts."""
    want = spec_expect(msg)
    h = msg.header
    if want is None and h["op"] not in service_ops:
        want = ("unknown_op", "op")
    # section 2: op and id come back where the header could be read and they are valid, else null
    readable = len(msg.header_bytes()) <= MAX_HEADER_BYTES and not _has_lone_surrogate(h)
    head = json.loads(reply[0])
    assert isinstance(head, dict) and head["v"] == 1, head
    assert head["id"] == (h.get("id") if readable and _valid_str(h.get("id"), 128) else None), head
    assert head["op"] == (h.get("op") if readable and _valid_str(h.get("op"), 64) else None), head
    if want is not None:
        assert head["ok"] is False and len(reply) == 1, head
        err = head["error"]
        assert (err["code"], err["field"]) == want, (err, h)
        assert isinstance(err["message"], str) and err["message"] and "\n" not in err["message"], err
        return
    assert head["ok"] is True, (head, h)
    if h["op"] == "ping":
        assert head["result"]["pong"] is True
        return
    # echo: the same descriptors and bytes back, with the SHA-256 of each buffer
    assert head["result"]["args"] == h.get("args", {})
    descs = h.get("buffers", [])
    assert head["buffers"] == descs
    assert reply[1:] == msg.frames
    assert head["result"]["sha256"] == {
        d["name"]: hashlib.sha256(b).hexdigest() for d, b in zip(descs, msg.frames)
    }


def test_spec_expect_names_the_rules_of_the_document():
    """The oracle itself, on hand-written cases whose answers are read off PROTOCOL.md's tables."""
    base = {"v": 1, "op": "echo", "id": "x", "args": {}}

    def exp(buffers, frames, **kw):
        return spec_expect(Message({**base, "buffers": buffers, **kw}, frames))

    d = {"name": "a", "dtype": "uint8"}
    assert exp([{**d, "shape": [2**63, 0]}], [b""]) == ("too_large", "buffers[0].shape")
    assert exp([{**d, "shape": [2**28, 0]}], [b""]) is None
    assert exp([{**d, "shape": [0, 3]}], [b""]) is None
    assert exp([{**d, "shape": [-1]}], [b""]) == ("bad_request", "buffers[0].shape")
    assert exp([{**d, "shape": [2]}], [b"\x00\x00"], v="1") == ("bad_request", "v")
    assert exp([{**d, "shape": [2]}], [b"\x00\x00"], v=2) == ("version_mismatch", "v")
    assert exp([{**d, "shape": [2]}], []) == ("bad_request", "buffers")
    assert exp([{**d, "shape": [2]}], [b"\x00"]) == ("bad_request", "buffers[0].shape")


def _run(endpoint: str, service: str, seed: int) -> tuple[int, dict[str, int]]:
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    ops = {"ping", "info", "echo"}
    gen = Generator(seed)
    outcomes: dict[str, int] = {}
    try:
        for n in range(MESSAGES_PER_SERVICE):
            msg = gen.message()
            sock.send_multipart([msg.header_bytes(), *msg.frames])
            assert sock.poll(10_000), f"message {n} got no reply: {service} stopped answering ({msg.header})"
            reply = sock.recv_multipart()
            check_reply(msg, reply, ops)
            want = spec_expect(msg)
            key = "ok" if want is None else f"{want[0]}:{want[1].split('.')[-1].split('[')[0]}"
            outcomes[key] = outcomes.get(key, 0) + 1
        sock.send_multipart([json.dumps({"v": 1, "op": "ping", "id": "sfz-final"}).encode()])
        assert sock.poll(5000)
        assert json.loads(sock.recv_multipart()[0])["result"]["pong"] is True
    finally:
        sock.close(0)
    return MESSAGES_PER_SERVICE, outcomes


@pytest.mark.parametrize("service", ["scene_service", "nn_service"])
def test_four_thousand_hostile_messages_each_get_the_specified_reply(service, request):
    endpoint = request.getfixturevalue(service)
    t0 = time.monotonic()
    sent, outcomes = _run(endpoint, service, seed=17 if service == "scene_service" else 18)
    elapsed = time.monotonic() - t0
    print(f"{service}: {sent} messages in {elapsed:.1f} s; outcomes {sorted(outcomes.items())}")
    # the generator must really reach success, the size guards and the zero-element-huge-dimension case
    assert outcomes.get("ok", 0) > 200 and outcomes.get("too_large:shape", 0) > 50
    assert outcomes.get("bad_request:shape", 0) > 100 and outcomes.get("bad_request:v", 0) > 5
