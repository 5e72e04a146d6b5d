"""Protocol v1 envelope: encode and decode of multipart messages, as pure functions.

A message is a list of frames. Frame 0 is a UTF-8 JSON header; frames 1..n are the buffers that the header's
`buffers` list declares, in order (raw little-endian C-order arrays, or PNG/JPEG images). PROTOCOL.md is the
normative text; this module implements it. Decode validates everything before use, in the order PROTOCOL.md
lists, and never unpickles anything: arrays are built with `np.frombuffer` over the received bytes (zero-copy,
read-only).

Every rejection raises OpError with the field it names; `DecodeBranch` names each reject branch so that the fuzz
test can prove that all of them were reached.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import OpError

PROTOCOL_VERSION = 1
SUPPORTED_VERSIONS = (1,)

MAX_FRAMES = 64
MAX_HEADER_BYTES = 64 * 1024
MAX_BUFFER_BYTES = 64 * 1024 * 1024
MAX_TOTAL_BYTES = 256 * 1024 * 1024
MAX_ELEMENTS = 2**28
# libzmq's own guard: it drops a frame above this and disconnects the peer (no reply is possible).
ZMQ_MAXMSGSIZE = 2 * MAX_BUFFER_BYTES
MAX_ID_CHARS = 128
MAX_NAME_CHARS = 64

DTYPES = ("uint8", "uint16", "int32", "int64", "float32", "float64", "bool")
ENCODINGS = ("png", "jpeg")
# Looked up once: numpy's dtype.name is a Python-level property, slow on a hot path.
_WIRE_DTYPE = {n: np.dtype(n).newbyteorder("<") for n in DTYPES}
_ITEMSIZE = {n: np.dtype(n).itemsize for n in DTYPES}
_NAME_OF = {np.dtype(n).newbyteorder(o): n for n in DTYPES for o in "<>=|"}
RESERVED_KEYS = frozenset({"v", "op", "id", "args", "buffers", "ok", "result", "error"})
REQUEST_KEYS = frozenset({"v", "op", "id", "args", "buffers"})
REPLY_KEYS = frozenset({"v", "op", "id", "ok", "result", "error", "buffers"})


class DecodeBranch:
    """Names of decode's reject branches (each OpError from decode carries one in `branch`)."""

    NO_FRAMES = "no_frames"
    TOO_MANY_FRAMES = "too_many_frames"
    HEADER_TOO_LARGE = "header_too_large"
    HEADER_NOT_UTF8 = "header_not_utf8"
    HEADER_NOT_JSON = "header_not_json"
    HEADER_NOT_OBJECT = "header_not_object"
    HEADER_NONFINITE = "header_nonfinite"
    HEADER_NOT_UNICODE = "header_not_unicode"
    VERSION_MISSING = "version_missing"
    VERSION_MISMATCH = "version_mismatch"
    OP_INVALID = "op_invalid"
    ID_INVALID = "id_invalid"
    UNKNOWN_KEY = "unknown_key"
    ARGS_NOT_OBJECT = "args_not_object"
    BUFFERS_NOT_LIST = "buffers_not_list"
    BUFFER_COUNT = "buffer_count"
    BUFFER_ENTRY = "buffer_entry"
    BUFFER_NAME = "buffer_name"
    BUFFER_DUPLICATE = "buffer_duplicate"
    BUFFER_DTYPE = "buffer_dtype"
    BUFFER_SHAPE = "buffer_shape"
    BUFFER_ELEMENTS = "buffer_elements"
    BUFFER_TOO_LARGE = "buffer_too_large"
    TOTAL_TOO_LARGE = "total_too_large"
    BUFFER_LENGTH = "buffer_length"
    BOOL_VALUES = "bool_values"
    IMAGE_ENCODING = "image_encoding"
    IMAGE_SHAPE = "image_shape"
    IMAGE_HEADER = "image_header"
    IMAGE_HEADER_MISMATCH = "image_header_mismatch"
    IMAGE_DECODE = "image_decode"
    REPLY_FIELDS = "reply_fields"

    @classmethod
    def all(cls) -> set[str]:
        return {v for k, v in vars(cls).items() if k.isupper()}


def _reject(code: str, branch: str, message: str, field: str | None) -> OpError:
    err = OpError(code, message, field)
    err.branch = branch  # type: ignore[attr-defined]
    return err


def _bad_request(branch: str, message: str, field: str | None) -> OpError:
    return _reject("bad_request", branch, message, field)


def _too_large(branch: str, message: str, field: str | None) -> OpError:
    return _reject("too_large", branch, message, field)


@dataclass(frozen=True)
class Image:
    """An image to send PNG- or JPEG-encoded: uint8 HxWx3 RGB (or HxWx1 grey)."""

    array: np.ndarray
    encoding: str = "png"
    quality: int = 95  # JPEG only


@dataclass
class Message:
    """A decoded request or reply. `buffers` maps names to arrays (images already decoded to RGB)."""

    header: dict
    buffers: dict[str, np.ndarray] = field(default_factory=dict)
    # The buffer frames as received (zmq.Frame or bytes) with their descriptors; echo returns them unchanged.
    raw: list[tuple[dict, Any]] = field(default_factory=list)

    @property
    def op(self) -> str:
        return self.header["op"]

    @property
    def id(self) -> str:
        return self.header["id"]

    @property
    def args(self) -> dict:
        return self.header.get("args", {})

    @property
    def ok(self) -> bool:
        return bool(self.header.get("ok"))

    @property
    def result(self) -> dict:
        return self.header.get("result", {})

    @property
    def error(self) -> dict:
        return self.header.get("error", {})


# ----------------------------------------------------------------------------------------------- encode


def _json_bytes(obj: dict) -> bytes:
    # allow_nan=False: JSON has no NaN; a handler that produces one is a bug reported as `internal`.
    text = json.dumps(obj, separators=(",", ":"), allow_nan=False, ensure_ascii=False)
    try:
        return text.encode("utf-8")
    except UnicodeEncodeError:
        # A lone surrogate (decode rejects them in requests, but a handler may build one) has no UTF-8 form;
        # ASCII escapes keep the reply valid JSON instead of failing to send any reply.
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("ascii")


def encode_image(img: Image) -> bytes:
    import cv2

    a = np.ascontiguousarray(img.array)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] not in (1, 3):
        raise ValueError("Image must be uint8 HxWx3 (RGB) or HxWx1")
    bgr = a[:, :, ::-1] if a.shape[2] == 3 else a
    if img.encoding == "png":
        ok, data = cv2.imencode(".png", bgr)
    elif img.encoding == "jpeg":
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(img.quality)])
    else:
        raise ValueError(f"unknown image encoding {img.encoding!r}")
    if not ok:
        raise ValueError("image encoding failed")
    return data.tobytes()


def _buffer_frames(buffers: dict[str, Any] | None) -> tuple[list[dict], list[Any]]:
    descs: list[dict] = []
    frames: list[Any] = []
    for name, value in (buffers or {}).items():
        if isinstance(value, Image):
            data = encode_image(value)
            descs.append(
                {"name": name, "encoding": value.encoding, "dtype": "uint8", "shape": list(value.array.shape)}
            )
            frames.append(data)
            continue
        if isinstance(value, tuple) and len(value) == 2 and isinstance(value[0], dict):
            # (descriptor, raw bytes) passed through unchanged (echo)
            descs.append(dict(value[0]))
            frames.append(value[1])
            continue
        a = np.asarray(value)
        dname = _NAME_OF.get(a.dtype)
        if dname is None:
            raise ValueError(f"buffer {name!r}: dtype {a.dtype} is not in the allowlist {DTYPES}")
        if a.dtype.byteorder == ">":
            a = a.astype(_WIRE_DTYPE[dname])
        if not a.flags.c_contiguous:
            a = a.copy(order="C")  # (np.ascontiguousarray would turn a 0-d array into 1-d)
        descs.append({"name": name, "dtype": dname, "shape": list(a.shape)})
        # memoryview over the array: pyzmq sends it without a copy when copy=False
        frames.append(memoryview(a.reshape(-1).view(np.uint8)) if a.size else b"")
    return descs, frames


def encode_request(op: str, id: str, args: dict | None = None, buffers: dict[str, Any] | None = None) -> list:
    descs, frames = _buffer_frames(buffers)
    header = {"v": PROTOCOL_VERSION, "op": op, "id": id, "args": args or {}, "buffers": descs}
    return [_json_bytes(header), *frames]


def encode_reply(op: str | None, id: str | None, result: dict, buffers: dict[str, Any] | None = None) -> list:
    descs, frames = _buffer_frames(buffers)
    header = {"v": PROTOCOL_VERSION, "op": op, "id": id, "ok": True, "result": result, "buffers": descs}
    return [_json_bytes(header), *frames]


def encode_error(op: str | None, id: str | None, error: OpError) -> list:
    header = {"v": PROTOCOL_VERSION, "op": op, "id": id, "ok": False, "error": error.to_json()}
    return [_json_bytes(header)]


def sha256_hex(data: bytes | memoryview) -> str:
    return hashlib.sha256(data).hexdigest()


# ----------------------------------------------------------------------------------------------- decode


def _frame_view(f: Any) -> memoryview:
    buf = getattr(f, "buffer", None)  # zmq.Frame (copy=False) exposes a memoryview without copying
    mv = memoryview(buf if buf is not None else f)
    return mv.cast("B") if mv.format != "B" or mv.ndim != 1 else mv


def _reject_nonfinite(token: str) -> Any:
    raise ValueError(token)


# A \uD800-\uDFFF escape is the only way JSON text that is valid UTF-8 can carry a lone surrogate; this cheap scan
# decides whether the exact (costlier) check has to run.
_SURROGATE_ESCAPE = re.compile(rb"\\u[dD][89a-fA-F]")


def _is_unicode_text(header: dict) -> bool:
    try:
        json.dumps(header, ensure_ascii=False).encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def parse_header(frame: memoryview) -> dict:
    """Frame 0 -> a JSON object, bounded in size, with NaN/Infinity rejected."""
    if frame.nbytes > MAX_HEADER_BYTES:
        raise _too_large(
            DecodeBranch.HEADER_TOO_LARGE,
            f"header is {frame.nbytes} bytes; the limit is {MAX_HEADER_BYTES}",
            "header",
        )
    raw = bytes(frame)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise _bad_request(DecodeBranch.HEADER_NOT_UTF8, "header is not UTF-8", "header") from None
    try:
        header = json.loads(text, parse_constant=_reject_nonfinite)
    except ValueError as e:
        if str(e) in ("NaN", "Infinity", "-Infinity"):
            raise _bad_request(
                DecodeBranch.HEADER_NONFINITE, "header contains NaN or Infinity", "header"
            ) from None
        raise _bad_request(DecodeBranch.HEADER_NOT_JSON, f"header is not JSON: {e}", "header") from None
    except RecursionError:
        raise _bad_request(DecodeBranch.HEADER_NOT_JSON, "header nests too deeply", "header") from None
    if not isinstance(header, dict):
        raise _bad_request(DecodeBranch.HEADER_NOT_OBJECT, "header must be a JSON object", "header")
    # A lone UTF-16 surrogate escape decodes to a str that cannot be encoded again: an id or op holding one would
    # make the reply unsendable, so the header is refused as a whole.
    if _SURROGATE_ESCAPE.search(raw) and not _is_unicode_text(header):
        raise _bad_request(
            DecodeBranch.HEADER_NOT_UNICODE,
            "header holds a lone UTF-16 surrogate escape (\\ud800-\\udfff without its pair)",
            "header",
        )
    return header


def recover_op_id(header: dict) -> tuple[str | None, str | None]:
    """The op and id of a (possibly invalid) header, where they are usable, for the error reply."""
    op = header.get("op")
    id_ = header.get("id")
    op = op if isinstance(op, str) and 0 < len(op) <= MAX_NAME_CHARS else None
    id_ = id_ if isinstance(id_, str) and 0 < len(id_) <= MAX_ID_CHARS else None
    return op, id_


def _check_common(header: dict, allowed: frozenset) -> None:
    if "v" not in header:
        raise _bad_request(DecodeBranch.VERSION_MISSING, "v (protocol version) is required", "v")
    v = header["v"]
    if isinstance(v, bool) or not isinstance(v, int):
        raise _bad_request(DecodeBranch.VERSION_MISSING, "v must be an integer", "v")
    if v not in SUPPORTED_VERSIONS:
        raise _reject(
            "version_mismatch",
            DecodeBranch.VERSION_MISMATCH,
            f"protocol version {v} is not supported; supported: {list(SUPPORTED_VERSIONS)}",
            "v",
        )
    op = header.get("op")
    if not isinstance(op, str) or not (0 < len(op) <= MAX_NAME_CHARS):
        raise _bad_request(DecodeBranch.OP_INVALID, "op must be a non-empty string", "op")
    id_ = header.get("id")
    if not isinstance(id_, str) or not (0 < len(id_) <= MAX_ID_CHARS):
        raise _bad_request(
            DecodeBranch.ID_INVALID, f"id must be a string of 1..{MAX_ID_CHARS} characters", "id"
        )
    for key in header:
        if key not in allowed:
            where = "inside args" if key not in RESERVED_KEYS else "only in the other direction"
            raise _bad_request(
                DecodeBranch.UNKNOWN_KEY, f"unexpected top-level key {key!r}; op fields belong {where}", key
            )


def _check_buffer_entry(i: int, entry: Any, names: set[str]) -> tuple[str, str, tuple[int, ...], str | None]:
    f = f"buffers[{i}]"
    if not isinstance(entry, dict):
        raise _bad_request(DecodeBranch.BUFFER_ENTRY, f"{f} must be an object", f)
    extra = set(entry) - {"name", "dtype", "shape", "encoding"}
    if extra:
        raise _bad_request(DecodeBranch.BUFFER_ENTRY, f"{f} has unknown keys {sorted(extra)}", f)
    name = entry.get("name")
    if not isinstance(name, str) or not (0 < len(name) <= MAX_NAME_CHARS):
        raise _bad_request(DecodeBranch.BUFFER_NAME, f"{f}.name must be a non-empty string", f + ".name")
    if name in names:
        raise _bad_request(DecodeBranch.BUFFER_DUPLICATE, f"buffer name {name!r} repeats", f + ".name")
    names.add(name)
    dtype = entry.get("dtype")
    if dtype not in DTYPES:
        raise _bad_request(
            DecodeBranch.BUFFER_DTYPE, f"{f}.dtype must be one of {list(DTYPES)}, got {dtype!r}", f + ".dtype"
        )
    shape = entry.get("shape")
    if (
        not isinstance(shape, list)
        or len(shape) > 8
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
    ):
        raise _bad_request(
            DecodeBranch.BUFFER_SHAPE,
            f"{f}.shape must be a list of at most 8 non-negative integers",
            f + ".shape",
        )
    encoding = entry.get("encoding")
    if encoding is not None:
        if encoding not in ENCODINGS:
            raise _bad_request(
                DecodeBranch.IMAGE_ENCODING, f"{f}.encoding must be one of {list(ENCODINGS)}", f + ".encoding"
            )
        if dtype != "uint8" or len(shape) != 3 or shape[2] not in (1, 3) or shape[0] == 0 or shape[1] == 0:
            raise _bad_request(
                DecodeBranch.IMAGE_SHAPE,
                f"{f}: an encoded image needs dtype uint8 and shape [H, W, 1|3] with H, W > 0",
                f + ".shape",
            )
    return name, dtype, tuple(shape), encoding


def _declared_sizes(descs: list, nframes: int) -> list[tuple[str, str, tuple[int, ...], str | None, int]]:
    """Validate every descriptor and the size limits before touching any buffer bytes."""
    if len(descs) != nframes:
        raise _bad_request(
            DecodeBranch.BUFFER_COUNT,
            f"header declares {len(descs)} buffers but {nframes} buffer frames arrived",
            "buffers",
        )
    names: set[str] = set()
    out = []
    total = 0
    for i, entry in enumerate(descs):
        name, dtype, shape, encoding = _check_buffer_entry(i, entry, names)
        # Zero dimensions are left out of the count: a shape like [2**63, 0] holds no element but no array can
        # have it (numpy refuses any shape whose non-zero dimensions multiply past its index range).
        extent = math.prod(d for d in shape if d)
        if extent > MAX_ELEMENTS:
            raise _too_large(
                DecodeBranch.BUFFER_ELEMENTS,
                # (the product itself is not printed: it may have more digits than Python converts to text)
                f"buffer {name!r}: the non-zero dimensions of its shape multiply to more than {MAX_ELEMENTS} "
                f"(the element limit)",
                f"buffers[{i}].shape",
            )
        nbytes = math.prod(shape) * _ITEMSIZE[dtype]
        if nbytes > MAX_BUFFER_BYTES:
            raise _too_large(
                DecodeBranch.BUFFER_TOO_LARGE,
                f"buffer {name!r} declares {nbytes} bytes; the limit is {MAX_BUFFER_BYTES}",
                f"buffers[{i}].shape",
            )
        total += nbytes
        if total > MAX_TOTAL_BYTES:
            raise _too_large(
                DecodeBranch.TOTAL_TOO_LARGE,
                f"buffers declare {total} bytes in total; the limit is {MAX_TOTAL_BYTES}",
                "buffers",
            )
        out.append((name, dtype, shape, encoding, nbytes))
    return out


def image_header_shape(data: memoryview, encoding: str) -> tuple[int, int, int]:
    """(H, W, C) from a PNG IHDR or a JPEG SOF marker, read without decoding the pixels.

    Raises ValueError when the header is missing or describes something other than 8-bit grey/RGB(A).
    """
    b = bytes(data[: min(len(data), 65536)]) if encoding == "jpeg" else bytes(data[:33])
    if encoding == "png":
        if len(b) < 33 or b[:8] != b"\x89PNG\r\n\x1a\n" or b[12:16] != b"IHDR":
            raise ValueError("not a PNG (bad signature or no IHDR)")
        w, h, depth, ctype = struct.unpack(">IIBB", b[16:26])
        if depth != 8:
            raise ValueError(f"PNG bit depth {depth}; only 8 is accepted")
        channels = {0: 1, 2: 3, 3: 3, 4: 1, 6: 3}.get(ctype)
        if channels is None:
            raise ValueError(f"PNG colour type {ctype} is not supported")
        return h, w, channels
    # JPEG: walk the marker segments to the first start-of-frame
    if len(b) < 4 or b[0] != 0xFF or b[1] != 0xD8:
        raise ValueError("not a JPEG (no SOI marker)")
    i = 2
    while i + 4 <= len(b):
        if b[i] != 0xFF:
            raise ValueError("corrupt JPEG marker stream")
        marker = b[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seglen = struct.unpack(">H", b[i + 2 : i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            if i + 10 > len(b):
                break
            precision, h, w, nc = struct.unpack(">BHHB", b[i + 4 : i + 10])
            if precision != 8:
                raise ValueError(f"JPEG precision {precision}; only 8 is accepted")
            return h, w, 1 if nc == 1 else 3
        i += 2 + seglen
    raise ValueError("JPEG has no start-of-frame marker in its first 64 KiB")


def _decode_image(name: str, i: int, data: memoryview, encoding: str, shape: tuple[int, ...]) -> np.ndarray:
    import cv2

    f = f"buffers[{i}]"
    try:
        h, w, c = image_header_shape(data, encoding)
    except (ValueError, struct.error) as e:
        raise _bad_request(DecodeBranch.IMAGE_HEADER, f"buffer {name!r}: {e}", f) from None
    # The decompression-bomb guard: the declared shape (already within the limits) must match the header.
    if (h, w) != shape[:2] or (c == 1) != (shape[2] == 1):
        raise _bad_request(
            DecodeBranch.IMAGE_HEADER_MISMATCH,
            f"buffer {name!r}: declared shape {list(shape)} but the {encoding} header says {[h, w, c]}",
            f + ".shape",
        )
    flag = cv2.IMREAD_GRAYSCALE if shape[2] == 1 else cv2.IMREAD_COLOR
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None:
        raise _bad_request(DecodeBranch.IMAGE_DECODE, f"buffer {name!r}: {encoding} does not decode", f)
    img = (
        img[:, :, None] if img.ndim == 2 else img[:, :, ::-1]
    )  # OpenCV decodes to BGR; keyloc images are RGB
    if img.shape != shape:
        raise _bad_request(
            DecodeBranch.IMAGE_DECODE,
            f"buffer {name!r}: decoded shape {list(img.shape)} differs from declared {list(shape)}",
            f + ".shape",
        )
    return np.ascontiguousarray(img)


def _decode_buffers(descs: list, frames: Sequence[memoryview], originals: Sequence[Any]) -> tuple[dict, list]:
    sized = _declared_sizes(descs, len(frames))
    buffers: dict[str, np.ndarray] = {}
    raw: list[tuple[dict, Any]] = []
    for i, ((name, dtype, shape, encoding, nbytes), data) in enumerate(zip(sized, frames)):
        # Keep the original frame object: a zmq.Frame re-sent as itself costs a reference count, whereas a
        # memoryview sent zero-copy goes through pyzmq's garbage-collector thread (measured: half the echo rate).
        raw.append((descs[i], originals[i]))
        if encoding is not None:
            buffers[name] = _decode_image(name, i, data, encoding, shape)
            continue
        if data.nbytes != nbytes:
            raise _bad_request(
                DecodeBranch.BUFFER_LENGTH,
                f"buffer {name!r}: shape {list(shape)} of {dtype} needs {nbytes} bytes, got {data.nbytes}",
                f"buffers[{i}].shape",
            )
        if dtype == "bool":
            u = np.frombuffer(data, np.uint8)
            if u.size and u.max() > 1:
                raise _bad_request(
                    DecodeBranch.BOOL_VALUES, f"buffer {name!r}: bool bytes must be 0 or 1", f"buffers[{i}]"
                )
        buffers[name] = np.frombuffer(data, _WIRE_DTYPE[dtype]).reshape(shape)
    return buffers, raw


def _decode(frames: Sequence[Any], check_header) -> Message:
    """The steps requests and replies share: frame count, header, `check_header(header)`, then the buffers."""
    if len(frames) == 0:
        raise _bad_request(DecodeBranch.NO_FRAMES, "empty message", "header")
    if len(frames) > MAX_FRAMES:
        raise _too_large(
            DecodeBranch.TOO_MANY_FRAMES, f"{len(frames)} frames; the limit is {MAX_FRAMES}", "buffers"
        )
    views = [_frame_view(f) for f in frames]
    header = check_header(parse_header(views[0]))
    descs = header.setdefault("buffers", [])
    if not isinstance(descs, list):
        raise _bad_request(DecodeBranch.BUFFERS_NOT_LIST, "buffers must be a list", "buffers")
    buffers, raw = _decode_buffers(descs, views[1:], frames[1:])
    return Message(header=header, buffers=buffers, raw=raw)


def _check_request(header: dict) -> dict:
    _check_common(header, REQUEST_KEYS)
    if not isinstance(header.setdefault("args", {}), dict):
        raise _bad_request(DecodeBranch.ARGS_NOT_OBJECT, "args must be a JSON object", "args")
    return header


def _check_reply(header: dict) -> dict:
    if header.get("op", "") is None or header.get("id", "") is None:
        # an error about an undecodable request carries null op/id
        header = {**header, "op": header.get("op") or "?", "id": header.get("id") or "?"}
    _check_common(header, REPLY_KEYS)
    ok = header.get("ok")
    if ok is True:
        if not isinstance(header.setdefault("result", {}), dict):
            raise _bad_request(DecodeBranch.REPLY_FIELDS, "result must be an object", "result")
    elif ok is False:
        if not isinstance(header.get("error"), dict):
            raise _bad_request(DecodeBranch.REPLY_FIELDS, "error must be an object", "error")
    else:
        raise _bad_request(DecodeBranch.REPLY_FIELDS, "ok must be true or false", "ok")
    return header


def decode_request(frames: Sequence[Any]) -> Message:
    """Frames of a request -> Message. Raises OpError (with `.branch`) on any violation."""
    return _decode(frames, _check_request)


def decode_reply(frames: Sequence[Any]) -> Message:
    """Frames of a reply -> Message. Raises OpError on violations (the client reports them as protocol errors)."""
    return _decode(frames, _check_reply)


def frames_nbytes(frames: Iterable[Any]) -> int:
    return sum(_frame_view(f).nbytes for f in frames)
