"""Encode/decode of protocol v1: every dtype, shape and encoding round-trips exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from protocol import envelope as E
from protocol.errors import OpError

DTYPES = [np.uint8, np.uint16, np.int32, np.int64, np.float32, np.float64, np.bool_]


def _frames_as_bytes(frames: list) -> list[bytes]:
    return [bytes(f) for f in frames]


@settings(max_examples=60, deadline=None)
@given(
    arrays=st.lists(
        st.sampled_from(DTYPES).flatmap(
            lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=6))
        ),
        max_size=5,
    ),
    args=st.dictionaries(
        st.text(min_size=1, max_size=8), st.integers() | st.text(max_size=10) | st.booleans()
    ),
)
def test_request_round_trip_preserves_every_array_bit_for_bit(arrays, args):
    buffers = {f"b{i}": a for i, a in enumerate(arrays)}
    frames = _frames_as_bytes(E.encode_request("echo", "id-1", args, buffers))
    msg = E.decode_request(frames)
    assert msg.op == "echo" and msg.id == "id-1" and msg.args == args
    assert list(msg.buffers) == list(buffers)
    for name, a in buffers.items():
        b = msg.buffers[name]
        assert b.dtype == a.dtype and b.shape == a.shape
        assert b.tobytes() == np.ascontiguousarray(a).tobytes()  # bit-exact, NaN payloads included


@settings(max_examples=30, deadline=None)
@given(
    h=st.integers(1, 40),
    w=st.integers(1, 40),
    c=st.sampled_from([1, 3]),
    seed=st.integers(0, 2**31 - 1),
)
def test_png_image_round_trips_exactly(h, w, c, seed):
    img = np.random.default_rng(seed).integers(0, 256, (h, w, c), dtype=np.uint8)
    frames = _frames_as_bytes(E.encode_request("echo", "x", {}, {"image": E.Image(img, "png")}))
    desc = json.loads(frames[0])["buffers"][0]
    assert desc == {"name": "image", "encoding": "png", "dtype": "uint8", "shape": [h, w, c]}
    out = E.decode_request(frames).buffers["image"]
    assert out.shape == (h, w, c) and np.array_equal(out, img)


def test_jpeg_image_decodes_to_declared_shape_and_close_colours():
    yy, xx = np.mgrid[0:48, 0:64]
    img = np.stack([xx * 4, yy * 5, np.full_like(xx, 128)], axis=-1).astype(np.uint8)
    frames = _frames_as_bytes(E.encode_request("echo", "x", {}, {"image": E.Image(img, "jpeg", 95)}))
    out = E.decode_request(frames).buffers["image"]
    assert out.shape == img.shape
    # lossy, but channel order must be RGB: a swapped R/B would be off by ~100
    assert np.abs(out.astype(int) - img).mean() < 3


def test_big_endian_input_is_sent_little_endian():
    a = np.arange(6, dtype=">f8").reshape(2, 3)
    frames = _frames_as_bytes(E.encode_request("echo", "x", {}, {"a": a}))
    assert frames[1] == np.arange(6, dtype="<f8").tobytes()
    assert np.array_equal(E.decode_request(frames).buffers["a"], a)


def test_decoded_arrays_are_views_of_the_received_frame():
    a = np.arange(1000, dtype=np.float64)
    frames = E.encode_request("echo", "x", {}, {"a": a})
    frame = bytearray(bytes(frames[1]))
    msg = E.decode_request([frames[0], frame])
    frame[0:8] = np.float64(-1).tobytes()
    assert msg.buffers["a"][0] == -1  # no copy was made


def test_reply_round_trip_and_error_reply():
    frames = _frames_as_bytes(
        E.encode_reply("render", "r1", {"hit": False}, {"depth": np.zeros((2, 2), np.float32)})
    )
    msg = E.decode_reply(frames)
    assert msg.ok and msg.result == {"hit": False} and msg.buffers["depth"].dtype == np.float32
    err = E.decode_reply(
        _frames_as_bytes(E.encode_error("render", "r1", OpError("bad_request", "K: bad", "K")))
    )
    assert not err.ok and err.error == {"code": "bad_request", "message": "K: bad", "field": "K"}


def test_nan_in_a_result_is_refused_at_encode():
    with pytest.raises(ValueError):
        E.encode_reply("x", "1", {"v": float("nan")})


def test_png_header_shape_is_read_without_decoding():
    img = np.zeros((7, 11, 3), np.uint8)
    data = E.encode_image(E.Image(img, "png"))
    assert E.image_header_shape(memoryview(data), "png") == (7, 11, 3)
    jpg = E.encode_image(E.Image(img, "jpeg"))
    assert E.image_header_shape(memoryview(jpg), "jpeg") == (7, 11, 3)
