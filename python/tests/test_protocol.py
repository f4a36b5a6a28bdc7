"""Framing, headers and PNG: the parts the Rust side must read byte for byte."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest
from wire import frame

from octorm_env import protocol as P


def test_the_docs_example_bytes_of_step_action_2():
    data = P.encode(P.STEP, {"action": 2})
    assert data == bytes.fromhex("11000000 05 0c000000 7b22616374696f6e223a327d".replace(" ", ""))
    assert len(data) == 21
    msg, used = P.decode(data)
    assert (msg.tag, msg.header, msg.blob, used) == (P.STEP, {"action": 2}, b"", 21)


def test_constants_and_tags():
    assert (P.PROTOCOL, P.VERSION) == ("game", 1)
    assert P.MAX_MESSAGE_BYTES == 33554432
    assert (P.MAX_FRAME_SIDE, P.MAX_FRAME_BYTES) == (16384, 64 << 20)
    assert [P.HELLO, P.WELCOME, P.ERROR, P.RESET, P.STEP, P.OBSERVATION, P.HEARTBEAT, P.BYE] == list(range(1, 9))
    assert P.Tag(6).name == "OBSERVATION"


def test_headers_are_compact_and_finite():
    assert P.dump_header({"a": [1, 2], "b": None}) == b'{"a":[1,2],"b":null}'
    with pytest.raises(P.ProtocolError, match="JSON"):
        P.encode(P.OBSERVATION, {"reward": float("nan")})
    with pytest.raises(P.ProtocolError, match="JSON"):
        P.encode(P.OBSERVATION, {"reward": float("inf")})


def test_an_observation_round_trips_with_its_blob():
    data = P.encode(P.OBSERVATION, {"frame_index": 0}, b"\x01\x02\x03")
    msg, used = P.decode(data + b"extra")
    assert msg.blob == b"\x01\x02\x03" and used == len(data)
    assert P.read_message(io.BytesIO(data)).blob == b"\x01\x02\x03"


@pytest.mark.parametrize(
    "data, text",
    [
        (struct.pack("<I", P.MAX_MESSAGE_BYTES + 1), "message of 33554433 bytes is over the limit of 33554432 bytes"),
        (struct.pack("<I", 0xFFFFFFFF), "is over the limit"),
        (struct.pack("<I", 4) + b"\x07\x00\x00\x00", "message of 4 bytes is shorter than the 5-byte minimum"),
        (frame(5, b'{"action":1}')[:-3], "message truncated: expected "),
        (b"\x11\x00", "message truncated: expected 4 bytes, got 2"),
        (frame(5, b"{}", h=3), "header length 3 overruns the 2 bytes of the message after it"),
        (frame(9, b"{}"), "unknown message tag 9"),
        (frame(0, b"{}"), "unknown message tag 0"),
        (frame(5, b'{"action":1}', b"abc"), "Step carries a 3-byte blob, but only an Observation carries one"),
        (frame(5, b'{"action":NaN}'), "malformed Step header: NaN is not a JSON number"),
        (frame(5, b'{"action":Infinity}'), "malformed Step header: Infinity"),
        (frame(5, b'{"action":-Infinity}'), "malformed Step header: -Infinity"),
        (frame(6, b'{"reward":1e999}'), "malformed Observation header: the number 1e999 is not finite"),
        (frame(5, b'{"action":1,"action":2}'), "malformed Step header: duplicate field `action`"),
        (frame(5, b"[1,2]"), "malformed Step header: expected a JSON object, got an array"),
        (frame(5, b""), "malformed Step header"),
        (frame(5, b"{'a':1}"), "malformed Step header"),
        (frame(1, b'{"client":"\xff"}'), "malformed Hello header: not UTF-8"),
        (frame(4, b"[" * 100000 + b"]" * 100000), "malformed Reset header"),
        (frame(4, b'{"seed":' + b"9" * 5000 + b"}"), "malformed Reset header"),
    ],
)
def test_each_framing_problem_is_a_protocol_error_with_the_shared_text(data, text):
    with pytest.raises(P.ProtocolError) as e:
        P.read_message(io.BytesIO(data))
    assert text in str(e.value)
    with pytest.raises(P.ProtocolError) as e:
        P.decode(data)
    assert text in str(e.value)


class _Counting(io.RawIOBase):
    """A stream that records how much was asked of it: the length check must come before
    any attempt to read (or allocate) the payload."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos, self.asked = data, 0, []

    def read(self, n: int = -1) -> bytes:
        self.asked.append(n)
        out = self.data[self.pos : self.pos + n]
        self.pos += len(out)
        return out


def test_the_length_is_checked_before_the_payload_is_read():
    src = _Counting(struct.pack("<I", 0x7FFFFFFF) + b"\x00" * 64)
    with pytest.raises(P.ProtocolError, match="over the limit"):
        P.read_message(src)
    assert src.pos == 4 and max(src.asked) == 4


def test_a_big_announced_message_is_read_in_bounded_chunks():
    n = 3 << 20
    data = struct.pack("<I", n) + bytes((6,)) + struct.pack("<I", 2) + b"{}" + b"\x00" * (n - 7)
    src = _Counting(data)
    assert len(P.read_message(src).blob) == n - 7
    assert max(src.asked) <= 1 << 20


def test_a_clean_end_between_messages_is_a_close_not_a_truncation():
    with pytest.raises(P.ConnectionClosed):
        P.read_message(io.BytesIO(b""))


def test_encode_refuses_what_the_receiver_would_refuse():
    with pytest.raises(P.ProtocolError, match="Step carries a 1-byte blob"):
        P.encode(P.STEP, {"action": 1}, b"x")
    with pytest.raises(P.ProtocolError, match="over the limit"):
        P.encode(P.OBSERVATION, {}, bytes(P.MAX_MESSAGE_BYTES))


# -- PNG --------------------------------------------------------------------------------------


def _rng_frame(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    img[: h // 2] = img[0, 0]  # flat areas as well as noise
    return img


@pytest.mark.parametrize("filter_type", [0, 1, 2, 3, 4])
def test_png_round_trips_with_every_filter(filter_type):
    img = _rng_frame(13, 17, filter_type)
    data = P.encode_png(img, filter_type=filter_type)
    assert data.startswith(P.PNG_SIGNATURE)
    out = P.decode_png(data, 17, 13)
    assert out.shape == (13, 17, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, img)


def _png(width: int, height: int, colour: int, rows: bytes, depth: int = 8, interlace: int = 0) -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, interlace)
    return P.PNG_SIGNATURE + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b"")


def test_png_grey_and_alpha_are_accepted_and_alpha_dropped():
    grey = _png(2, 1, 0, b"\x00\x10\x20")
    np.testing.assert_array_equal(P.decode_png(grey), [[[16, 16, 16], [32, 32, 32]]])
    grey_alpha = _png(1, 1, 4, b"\x00\x40\xff")
    np.testing.assert_array_equal(P.decode_png(grey_alpha), [[[64, 64, 64]]])
    rgba = _png(1, 1, 6, b"\x00\x01\x02\x03\x04")
    np.testing.assert_array_equal(P.decode_png(rgba), [[[1, 2, 3]]])


def test_png_refusals():
    good = P.encode_png(_rng_frame(4, 4))
    with pytest.raises(P.ProtocolError, match="bad frame: 3 bytes that do not start with the PNG signature"):
        P.decode_png(b"abc")
    with pytest.raises(P.ProtocolError, match="the PNG is 4x4, but the header says 5x4"):
        P.decode_png(good, 5, 4)
    corrupt = bytearray(good)
    corrupt[40] ^= 0xFF
    with pytest.raises(P.ProtocolError, match="bad frame"):
        P.decode_png(bytes(corrupt))
    with pytest.raises(P.ProtocolError, match="bad frame"):
        P.decode_png(good[:-5])
    with pytest.raises(P.ProtocolError, match="outside 1..=16384"):
        P.decode_png(_png(16385, 1, 2, b""))
    with pytest.raises(P.ProtocolError, match="over the 67108864 accepted"):
        P.decode_png(_png(16384, 16384, 2, b""))
    with pytest.raises(P.ProtocolError, match="bit depth 16"):
        P.decode_png(_png(1, 1, 2, b"\x00" + b"\x00" * 6, depth=16))
    with pytest.raises(P.ProtocolError, match="colour type 3"):
        P.decode_png(_png(1, 1, 3, b"\x00\x00"))
    with pytest.raises(P.ProtocolError, match="interlaced"):
        P.decode_png(_png(1, 1, 2, b"\x00\x00\x00\x00", interlace=1))
    with pytest.raises(P.ProtocolError, match="filter type 7"):
        P.decode_png(_png(1, 1, 2, b"\x07\x00\x00\x00"))
    # Image data that inflates past what the declared size needs is refused without being
    # inflated whole.
    with pytest.raises(P.ProtocolError, match="expected"):
        P.decode_png(_png(1, 1, 2, b"\x00" * 10_000_000))


def test_decode_frame_checks_the_header_against_the_blob():
    img = _rng_frame(3, 2)
    header = {"width": 2, "height": 3, "encoding": "rgb8"}
    np.testing.assert_array_equal(P.decode_frame(header, img.tobytes()), img)
    with pytest.raises(P.ProtocolError, match="bad frame: 17 bytes, but 2x3 rgb8 needs 18"):
        P.decode_frame(header, img.tobytes()[:-1])
    png = dict(header, encoding="png")
    np.testing.assert_array_equal(P.decode_frame(png, P.encode_png(img)), img)
    with pytest.raises(P.ProtocolError, match="outside"):
        P.decode_frame({"width": 0, "height": 3, "encoding": "rgb8"}, b"")
    with pytest.raises(P.ProtocolError, match="encoding"):
        P.decode_frame(dict(header, encoding="jpeg"), b"")


def test_truncation_counts_the_payload_on_a_stream_and_the_frame_in_a_buffer():
    # As the Rust side: a stream reads the prefix, then counts the payload; a buffer counts
    # the whole frame, prefix included.
    cut = P.encode(P.STEP, {"action": 1})[:-3]
    with pytest.raises(P.ProtocolError, match=r"^message truncated: expected 17 bytes, got 14$"):
        P.read_message(io.BytesIO(cut))
    with pytest.raises(P.ProtocolError, match=r"^message truncated: expected 21 bytes, got 18$"):
        P.decode(cut)
