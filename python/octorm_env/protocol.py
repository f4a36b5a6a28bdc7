"""The octorm game protocol's framing and messages (``docs/game-protocol.md``).

This module is the Python twin of the trainer's ``src/env/remote/protocol.rs``: the same
frames, limits and error texts, so a message either side writes is one the other reads, and a
message either side refuses is refused by both with the same words.

Every message is one frame::

    u32 LE  N        payload length, 5 <= N <= MAX_MESSAGE_BYTES
    u8      tag      message kind (Tag)
    u32 LE  H        header length, H <= N - 5
    H bytes header   a UTF-8 JSON object
    N-5-H   blob     only an Observation carries one (its frame)

A receiver checks ``N`` before it allocates anything and grows its buffer only as bytes
arrive, so a peer that announces 32 MiB and sends nothing costs nothing. Nothing here raises
anything but :class:`ProtocolError` (or ``OSError`` from the stream itself) on any input.
"""

from __future__ import annotations

import enum
import json
import math
import socket
import struct
import time
import zlib
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

PROTOCOL = "game"
VERSION = 1
#: The largest payload accepted or sent (a 4K RGB frame fits).
MAX_MESSAGE_BYTES = 32 * 1024 * 1024
#: Tag byte plus header length: the smallest payload.
MIN_PAYLOAD = 5
#: The largest frame side accepted, in pixels.
MAX_FRAME_SIDE = 16384
#: The largest frame accepted as decoded RGB bytes: a PNG of a few hundred kilobytes can
#: declare a frame of gigabytes, so the size is checked before anything is decoded.
MAX_FRAME_BYTES = 64 << 20
#: Most keys of a multi-binary space, and most components of a multi-discrete one.
MAX_KEYS = 32
#: Most actions of a discrete space, and most combinations of a multi-discrete one.
MAX_ACTIONS = 1024
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

_U32 = struct.Struct("<I")


class Tag(enum.IntEnum):
    """Message kinds; the numbers are the wire's tag byte, shared with the Hollow Knight
    protocol."""

    HELLO = 1
    WELCOME = 2
    ERROR = 3
    RESET = 4
    STEP = 5
    OBSERVATION = 6
    HEARTBEAT = 7
    BYE = 8


HELLO, WELCOME, ERROR, RESET, STEP, OBSERVATION, HEARTBEAT, BYE = (t.value for t in Tag)

TAG_NAMES = {
    1: "Hello",
    2: "Welcome",
    3: "Error",
    4: "Reset",
    5: "Step",
    6: "Observation",
    7: "Heartbeat",
    8: "Bye",
}

#: ``Error.code`` values; a receiver reads any other as ``other``.
ERROR_CODES = ("version_mismatch", "bad_token", "bad_request", "not_ready", "env_error", "internal")


class ProtocolError(Exception):
    """A message that cannot be read or must be refused; ``str()`` is the text for people
    (and for the ``Error`` message the server sends back)."""


class ConnectionClosed(ProtocolError):
    """The stream ended cleanly between messages: the peer went away, nothing was cut."""

    def __init__(self) -> None:
        super().__init__("the connection was closed")


class ReadTimeout(ProtocolError):
    """The deadline passed before a whole message arrived."""


class PeerError(ProtocolError):
    """The peer sent an ``Error`` message."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"the peer reported an error ({code}): {message}")
        self.code = code
        self.message = message


def tag_name(tag: int) -> str:
    """The message kind's name, for error texts (``tag 9`` for an unknown one)."""
    return TAG_NAMES.get(tag, f"tag {tag}")


@dataclass
class Message:
    """One decoded frame: its tag, its JSON header and (an Observation only) its blob."""

    tag: int
    header: Dict[str, Any] = field(default_factory=dict)
    blob: bytes = b""

    @property
    def kind(self) -> str:
        return tag_name(self.tag)


# --------------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------------


class _HeaderError(ValueError):
    pass


def _refuse_constant(name: str) -> Any:
    # NaN, Infinity and -Infinity are Python's extensions, not JSON.
    raise _HeaderError(f"{name} is not a JSON number (numbers must be finite)")


def _finite_float(text: str) -> float:
    # `1e999` parses to infinity without passing through parse_constant.
    value = float(text)
    if not math.isfinite(value):
        raise _HeaderError(f"the number {text[:40]} is not finite")
    return value


def _no_duplicates(pairs: List[Tuple[str, Any]]) -> Dict[str, Any]:
    # A header with a field twice has no one meaning; the trainer's serde refuses it too.
    out: Dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _HeaderError(f"duplicate field `{key}`")
        out[key] = value
    return out


def parse_header(kind: str, header: bytes) -> Dict[str, Any]:
    """The header as a dict, or ``ProtocolError('malformed <Kind> header: ...')``."""
    try:
        text = header.decode("utf-8")
        value = json.loads(
            text,
            parse_constant=_refuse_constant,
            parse_float=_finite_float,
            object_pairs_hook=_no_duplicates,
        )
    except UnicodeDecodeError as e:
        raise ProtocolError(f"malformed {kind} header: not UTF-8 ({e.reason} at byte {e.start})") from None
    except RecursionError:
        raise ProtocolError(f"malformed {kind} header: nested too deeply") from None
    except ValueError as e:
        # JSONDecodeError, _HeaderError and int-too-long errors are all ValueErrors.
        raise ProtocolError(f"malformed {kind} header: {e}") from None
    if not isinstance(value, dict):
        raise ProtocolError(
            f"malformed {kind} header: expected a JSON object, got {json_type(value)}"
        )
    return value


def json_type(value: Any) -> str:
    """How a decoded JSON value reads in an error message ("an array", "null", ...)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    return "an object"


def dump_header(header: Dict[str, Any]) -> bytes:
    """Compact JSON (``{"action":2}``, as the doc's example bytes), finite numbers only."""
    try:
        return json.dumps(header, separators=(",", ":"), allow_nan=False).encode("ascii")
    except (TypeError, ValueError) as e:
        raise ProtocolError(f"cannot write the header as JSON: {e}") from None


# --------------------------------------------------------------------------------------------
# Framing
# --------------------------------------------------------------------------------------------


def encode(tag: int, header: Optional[Dict[str, Any]] = None, blob: bytes = b"") -> bytes:
    """The whole frame: length prefix, tag, header length, header, blob. A blob on anything
    but an Observation, or a frame over the limit, is refused here rather than sent."""
    if not isinstance(tag, int) or not 0 <= tag <= 255:
        raise ProtocolError(f"tag {tag!r} is not a byte")
    blob = bytes(blob)
    if blob and tag != OBSERVATION:
        raise ProtocolError(
            f"{tag_name(tag)} carries a {len(blob)}-byte blob, but only an Observation carries one"
        )
    head = dump_header({} if header is None else header)
    n = MIN_PAYLOAD + len(head) + len(blob)
    if n > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {n} bytes is over the limit of {MAX_MESSAGE_BYTES} bytes")
    return b"".join((_U32.pack(n), bytes((tag,)), _U32.pack(len(head)), head, blob))


def check_length(n: int) -> int:
    """``N`` against the limits, before anything is allocated for it."""
    if n > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {n} bytes is over the limit of {MAX_MESSAGE_BYTES} bytes")
    if n < MIN_PAYLOAD:
        raise ProtocolError(
            f"message of {n} bytes is shorter than the {MIN_PAYLOAD}-byte minimum "
            "(tag and header length)"
        )
    return n


def decode_payload(payload: bytes) -> Message:
    """One payload (the bytes after the length prefix) as a :class:`Message`."""
    n = len(payload)
    check_length(n)
    tag = payload[0]
    (h,) = _U32.unpack_from(payload, 1)
    available = n - MIN_PAYLOAD
    if h > available:
        raise ProtocolError(f"header length {h} overruns the {available} bytes of the message after it")
    if tag not in TAG_NAMES:
        raise ProtocolError(f"unknown message tag {tag}")
    kind = TAG_NAMES[tag]
    split = MIN_PAYLOAD + h
    blob = bytes(payload[split:])
    if blob and tag != OBSERVATION:
        raise ProtocolError(f"{kind} carries a {len(blob)}-byte blob, but only an Observation carries one")
    header = parse_header(kind, bytes(payload[MIN_PAYLOAD:split]))
    return Message(tag, header, blob)


def decode(buf: bytes) -> Tuple[Message, int]:
    """The first frame in ``buf`` and the bytes it used; a buffer that ends inside the frame
    is a truncation."""
    if len(buf) < 4:
        raise ProtocolError(f"message truncated: expected 4 bytes, got {len(buf)}")
    (n,) = _U32.unpack_from(buf, 0)
    check_length(n)
    end = 4 + n
    if len(buf) < end:
        raise ProtocolError(f"message truncated: expected {end} bytes, got {len(buf)}")
    return decode_payload(buf[4:end]), end


Source = Any  # a socket.socket, or a binary file-like object with read()


def _read_some(src: Source, want: int, deadline: Optional[float]) -> bytes:
    if hasattr(src, "recv"):
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ReadTimeout("timed out waiting for a message")
            src.settimeout(left)
        try:
            return src.recv(want)
        except socket.timeout:
            raise ReadTimeout("timed out waiting for a message") from None
    chunk = src.read(want)
    return b"" if chunk is None else bytes(chunk)


def _read_up_to(src: Source, n: int, deadline: Optional[float]) -> bytes:
    """Up to ``n`` bytes, fewer only where the stream ended."""
    buf = bytearray()
    while len(buf) < n:
        chunk = _read_some(src, min(n - len(buf), 1 << 20), deadline)
        if not chunk:
            break
        buf += chunk
    return bytes(buf)


def read_message(src: Source, *, deadline: Optional[float] = None) -> Message:
    """Reads one message from a socket or binary file.

    ``deadline`` (a ``time.monotonic()`` value) bounds the whole message, not each read, so
    a peer trickling a byte at a time cannot hold the reader past it. The stream ending
    before the first byte is :class:`ConnectionClosed`; ending inside a message is a
    truncation.
    """
    prefix = _read_up_to(src, 4, deadline)
    if not prefix:
        raise ConnectionClosed()
    if len(prefix) < 4:
        raise ProtocolError(f"message truncated: expected 4 bytes, got {len(prefix)}")
    (n,) = _U32.unpack(prefix)
    check_length(n)
    payload = _read_up_to(src, n, deadline)
    if len(payload) < n:
        raise ProtocolError(f"message truncated: expected {n} bytes, got {len(payload)}")
    return decode_payload(payload)


def write_message(dst: Source, tag: int, header: Optional[Dict[str, Any]] = None, blob: bytes = b"") -> None:
    """Encodes and sends one message (``sendall`` on a socket, ``write`` and ``flush`` on a
    file)."""
    frame = encode(tag, header, blob)
    if hasattr(dst, "sendall"):
        dst.sendall(frame)
    else:
        dst.write(frame)
        dst.flush()


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------


def check_frame_size(width: int, height: int) -> None:
    """A frame side of 0 or over the limit, or a frame over the decoded-bytes limit, is
    refused before anything is decoded."""
    if not (1 <= width <= MAX_FRAME_SIDE and 1 <= height <= MAX_FRAME_SIDE):
        raise ProtocolError(
            f"frame size {width}x{height} is outside 1..={MAX_FRAME_SIDE} pixels a side"
        )
    nbytes = width * height * 3
    if nbytes > MAX_FRAME_BYTES:
        raise ProtocolError(
            f"frame size {width}x{height} decodes to {nbytes} bytes, over the {MAX_FRAME_BYTES} accepted"
        )


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def _paeth_predict(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    a16, b16, c16 = (x.astype(np.int16) for x in (a, b, c))
    p = a16 + b16 - c16
    pa, pb, pc = np.abs(p - a16), np.abs(p - b16), np.abs(p - c16)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c)).astype(np.uint8)


def encode_png(frame: np.ndarray, *, filter_type: int = 1, level: int = 6) -> bytes:
    """An 8-bit RGB PNG of an ``(H, W, 3)`` uint8 frame, with no dependency but zlib.

    Every row uses ``filter_type`` (0 none, 1 sub, 2 up, 3 average, 4 Paeth); sub compresses
    the flat colours of game frames well and costs one vectorised subtraction.
    """
    frame = np.ascontiguousarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"encode_png needs an (H, W, 3) uint8 frame, got {frame.shape} {frame.dtype}")
    if filter_type not in (0, 1, 2, 3, 4):
        raise ValueError(f"PNG filter type {filter_type} is not 0..4")
    h, w, _ = frame.shape
    check_frame_size(w, h)
    raw = frame.reshape(h, w * 3)
    bpp = 3
    left = np.zeros_like(raw)
    left[:, bpp:] = raw[:, :-bpp]
    up = np.zeros_like(raw)
    up[1:] = raw[:-1]
    if filter_type == 0:
        filtered = raw
    elif filter_type == 1:
        filtered = raw - left
    elif filter_type == 2:
        filtered = raw - up
    elif filter_type == 3:
        filtered = raw - ((left.astype(np.uint16) + up) // 2).astype(np.uint8)
    else:
        upleft = np.zeros_like(raw)
        upleft[1:, bpp:] = raw[:-1, :-bpp]
        filtered = raw - _paeth_predict(left, up, upleft)
    rows = np.empty((h, w * 3 + 1), dtype=np.uint8)
    rows[:, 0] = filter_type
    rows[:, 1:] = filtered
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"".join(
        (
            PNG_SIGNATURE,
            _png_chunk(b"IHDR", ihdr),
            _png_chunk(b"IDAT", zlib.compress(rows.tobytes(), level)),
            _png_chunk(b"IEND", b""),
        )
    )


_PNG_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}


def _unfilter_row(ftype: int, row: bytearray, prev: bytes, bpp: int) -> bytes:
    """Undoes one row's filter. Sub and up are running sums, vectorised; average and Paeth
    depend on bytes already undone in the same row, so they go byte by byte (a decoder for
    tests and tools, not a hot path: the server only encodes)."""
    n = len(row)
    if ftype == 0:
        return bytes(row)
    if ftype == 1:
        px = np.frombuffer(bytes(row), dtype=np.uint8).reshape(n // bpp, bpp)
        return np.cumsum(px, axis=0, dtype=np.uint8).tobytes()
    if ftype == 2:
        cur = np.frombuffer(bytes(row), dtype=np.uint8)
        return (cur + np.frombuffer(prev, dtype=np.uint8)).tobytes()
    if ftype == 3:
        for i in range(n):
            a = row[i - bpp] if i >= bpp else 0
            row[i] = (row[i] + ((a + prev[i]) >> 1)) & 0xFF
    elif ftype == 4:
        for i in range(n):
            a = row[i - bpp] if i >= bpp else 0
            b = prev[i]
            c = prev[i - bpp] if i >= bpp else 0
            p = a + b - c
            pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
            pred = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
            row[i] = (row[i] + pred) & 0xFF
    else:
        raise ProtocolError(f"bad frame: PNG row filter type {ftype} is not 0..4")
    return bytes(row)


def decode_png(data: bytes, width: Optional[int] = None, height: Optional[int] = None) -> np.ndarray:
    """An 8-bit PNG (grey, grey+alpha, RGB or RGBA, not interlaced) as an ``(H, W, 3)`` uint8
    frame; alpha is dropped and grey expanded. With ``width``/``height`` a PNG of another size
    is refused. The declared size is checked before the image data is inflated, and the
    inflation is capped at what that size needs, so a small PNG cannot expand to gigabytes.
    """
    bad = lambda detail: ProtocolError(f"bad frame: {detail}")  # noqa: E731
    data = bytes(data)
    if not data.startswith(PNG_SIGNATURE):
        raise bad(f"{len(data)} bytes that do not start with the PNG signature")
    pos = len(PNG_SIGNATURE)
    ihdr: Optional[Tuple[int, ...]] = None
    idat = bytearray()
    ended = False
    while pos < len(data):
        if pos + 8 > len(data):
            raise bad("not a readable PNG: a chunk header is cut off")
        (length,) = struct.unpack_from(">I", data, pos)
        kind = data[pos + 4 : pos + 8]
        body_end = pos + 8 + length
        if body_end + 4 > len(data):
            raise bad(f"not a readable PNG: chunk {kind!r} is cut off")
        body = data[pos + 8 : body_end]
        (crc,) = struct.unpack_from(">I", data, body_end)
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            raise bad(f"not a readable PNG: chunk {kind!r} fails its CRC")
        pos = body_end + 4
        if kind == b"IHDR":
            if len(body) != 13:
                raise bad("not a readable PNG: IHDR is not 13 bytes")
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        elif kind == b"IEND":
            ended = True
            break
    if ihdr is None:
        raise bad("not a readable PNG: no IHDR chunk")
    if not ended:
        raise bad("not a readable PNG: no IEND chunk")
    w, h, depth, colour, compression, filter_method, interlace = ihdr
    if (width is not None and w != width) or (height is not None and h != height):
        raise bad(f"the PNG is {w}x{h}, but the header says {width}x{height}")
    try:
        check_frame_size(w, h)
    except ProtocolError as e:
        raise bad(str(e)) from None
    if depth != 8 or colour not in _PNG_CHANNELS:
        raise bad(
            f"PNG of bit depth {depth} and colour type {colour}; only 8-bit grey, grey+alpha, "
            "RGB and RGBA are accepted"
        )
    if compression != 0 or filter_method != 0 or interlace != 0:
        raise bad("interlaced or non-standard PNG; only plain non-interlaced PNGs are accepted")
    channels = _PNG_CHANNELS[colour]
    stride = w * channels
    need = h * (stride + 1)
    try:
        inflater = zlib.decompressobj()
        raw = inflater.decompress(bytes(idat), need + 1)
    except zlib.error as e:
        raise bad(f"not a readable PNG: {e}") from None
    if len(raw) != need:
        raise bad(f"PNG image data is {len(raw)}{'+' if len(raw) > need else ''} bytes, {need} expected")
    out = bytearray(h * stride)
    prev = bytes(stride)
    for y in range(h):
        start = y * (stride + 1)
        row = _unfilter_row(raw[start], bytearray(raw[start + 1 : start + 1 + stride]), prev, channels)
        out[y * stride : (y + 1) * stride] = row
        prev = row
    img = np.frombuffer(bytes(out), dtype=np.uint8).reshape(h, w, channels)
    if channels in (1, 2):
        return np.ascontiguousarray(np.repeat(img[:, :, :1], 3, axis=2))
    return np.ascontiguousarray(img[:, :, :3])


def decode_frame(header: Dict[str, Any], blob: bytes) -> np.ndarray:
    """An Observation's frame as an ``(height, width, 3)`` uint8 array, checked against its
    header's size and encoding."""
    width, height, encoding = header.get("width"), header.get("height"), header.get("encoding")
    if not (_is_int(width) and _is_int(height)):
        raise ProtocolError("invalid Observation: `width` and `height` must be integers")
    check_frame_size(width, height)
    if encoding == "rgb8":
        expected = width * height * 3
        if len(blob) != expected:
            raise ProtocolError(f"bad frame: {len(blob)} bytes, but {width}x{height} rgb8 needs {expected}")
        return np.frombuffer(blob, dtype=np.uint8).reshape(height, width, 3)
    if encoding == "png":
        return decode_png(blob, width, height)
    raise ProtocolError(f"invalid Observation: unknown `encoding` {encoding!r} (\"rgb8\" or \"png\")")


def _is_int(value: Any) -> bool:
    """A JSON integer: ``True`` and ``1.0`` are not."""
    return isinstance(value, int) and not isinstance(value, bool)


__all__ = [
    "PROTOCOL",
    "VERSION",
    "MAX_MESSAGE_BYTES",
    "MAX_FRAME_SIDE",
    "MAX_FRAME_BYTES",
    "MAX_KEYS",
    "MAX_ACTIONS",
    "Tag",
    "HELLO",
    "WELCOME",
    "ERROR",
    "RESET",
    "STEP",
    "OBSERVATION",
    "HEARTBEAT",
    "BYE",
    "ERROR_CODES",
    "Message",
    "ProtocolError",
    "ConnectionClosed",
    "ReadTimeout",
    "PeerError",
    "encode",
    "decode",
    "decode_payload",
    "read_message",
    "write_message",
    "parse_header",
    "dump_header",
    "check_frame_size",
    "encode_png",
    "decode_png",
    "decode_frame",
    "tag_name",
    "json_type",
]
