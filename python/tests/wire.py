"""Byte-level helpers for tests that speak to a server without the client's checks."""

from __future__ import annotations

import socket
import struct
import time
from typing import Any, Dict, Optional, Tuple

from octorm_env import protocol as P

HK_HELLO = {"version": 1, "token": "", "client": "octorm 0.1.0"}
GAME_HELLO = {"protocol": "game", "version": 1, "token": "", "client": "test"}


def frame(tag: int, header: bytes, blob: bytes = b"", n: Optional[int] = None, h: Optional[int] = None) -> bytes:
    """A frame built by hand, so a test can lie about ``N`` or ``H``."""
    payload = bytes((tag,)) + struct.pack("<I", len(header) if h is None else h) + header + blob
    return struct.pack("<I", len(payload) if n is None else n) + payload


def connect(address: Tuple[str, int], timeout: float = 5.0) -> socket.socket:
    s = socket.create_connection(address, timeout=timeout)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def recv(sock: socket.socket, timeout: float = 5.0) -> P.Message:
    return P.read_message(sock, deadline=time.monotonic() + timeout)


def expect_error(sock: socket.socket, code: str, timeout: float = 5.0) -> str:
    """The Error the server sent (skipping Heartbeats), after which it must close."""
    while True:
        msg = recv(sock, timeout)
        if msg.tag != P.HEARTBEAT:
            break
    assert msg.tag == P.ERROR, f"expected Error{{{code}}}, got {msg.kind} {msg.header}"
    assert msg.header["code"] == code, msg.header
    assert isinstance(msg.header["message"], str) and msg.header["message"]
    expect_closed(sock, timeout)
    return msg.header["message"]


def expect_closed(sock: socket.socket, timeout: float = 5.0) -> None:
    """The server must close next (then this side closes too, so the server's short drain
    after an Error ends at once)."""
    try:
        msg = recv(sock, timeout)
    except (P.ConnectionClosed, ConnectionResetError):
        return
    finally:
        sock.close()
    raise AssertionError(f"expected the server to close, got {msg.kind} {msg.header}")


def session(address: Tuple[str, int], **hello: Any) -> Tuple[socket.socket, Dict[str, Any]]:
    """A raw socket past the handshake, and the Welcome."""
    s = connect(address)
    header = dict(GAME_HELLO, **hello)
    s.sendall(P.encode(P.HELLO, header))
    msg = recv(s)
    assert msg.tag == P.WELCOME, (msg.kind, msg.header)
    return s, msg.header
