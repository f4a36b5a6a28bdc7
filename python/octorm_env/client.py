"""A minimal trainer-side client of the game protocol.

octorm's trainer is the real client (``src/env/remote/``); this one exists so a server can be
checked from Python (the tests, a smoke test of a new game) without building octorm. It is
strict where the trainer is: a Welcome of another protocol or version, or a frame that does
not match the Welcome, is an error.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np

from . import __version__
from . import protocol as P

Address = Union[str, Tuple[str, int]]


@dataclass
class Observation:
    """One Observation: its header and its decoded ``(height, width, 3)`` frame."""

    header: Dict[str, Any]
    frame: np.ndarray

    @property
    def frame_index(self) -> int:
        return int(self.header["frame_index"])

    @property
    def reward(self) -> float:
        return float(self.header.get("reward", 0.0))

    @property
    def terminated(self) -> bool:
        return bool(self.header.get("terminated", False))

    @property
    def truncated(self) -> bool:
        return bool(self.header.get("truncated", False))

    @property
    def lives(self) -> Optional[int]:
        return self.header.get("lives")


def _split(address: Address) -> Tuple[str, int]:
    if isinstance(address, tuple):
        return address[0], int(address[1])
    from .server import parse_address

    return parse_address(address)


class GameClient:
    """Connects, sends Hello and reads the Welcome (``handshake=False`` leaves the socket
    bare, for tests that speak to the server byte by byte)."""

    def __init__(
        self,
        address: Address,
        token: str = "",
        *,
        client: str = f"octorm_env client {__version__}",
        timeout: float = 10.0,
        handshake: bool = True,
    ) -> None:
        self.timeout = timeout
        self.sock = socket.create_connection(_split(address), timeout=timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.welcome: Dict[str, Any] = {}
        if handshake:
            try:
                self.hello(token, client)
            except BaseException:
                self.close()
                raise

    @property
    def env(self) -> Dict[str, Any]:
        return self.welcome.get("env", {})

    def send(self, tag: int, header: Optional[Dict[str, Any]] = None, blob: bytes = b"") -> None:
        P.write_message(self.sock, tag, header, blob)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def recv(self, timeout: Optional[float] = None) -> P.Message:
        """The next message that is not a Heartbeat, within ``timeout`` (default: the
        client's) for the whole message."""
        limit = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + limit
        while True:
            msg = P.read_message(self.sock, deadline=deadline)
            if msg.tag != P.HEARTBEAT:
                return msg

    def _expect(self, tag: int) -> P.Message:
        msg = self.recv()
        if msg.tag == P.ERROR:
            raise P.PeerError(str(msg.header.get("code", "other")), str(msg.header.get("message", "")))
        if msg.tag != tag:
            raise P.ProtocolError(f"unexpected {msg.kind} message while waiting for {P.tag_name(tag)}")
        return msg

    def hello(self, token: str = "", client: str = f"octorm_env client {__version__}") -> Dict[str, Any]:
        self.send(P.HELLO, {"protocol": P.PROTOCOL, "version": P.VERSION, "token": token, "client": client})
        welcome = self._expect(P.WELCOME).header
        if welcome.get("protocol") != P.PROTOCOL:
            raise P.ProtocolError(
                "the server answered with a Welcome without \"protocol\": \"game\" (a Hollow Knight bridge?)"
            )
        if welcome.get("version") != P.VERSION:
            raise P.ProtocolError(
                f"the server speaks protocol version {welcome.get('version')!r}, this client speaks {P.VERSION}"
            )
        env = welcome.get("env")
        if not isinstance(env, dict):
            raise P.ProtocolError("malformed Welcome header: missing field `env`")
        P.check_frame_size(env.get("width", 0), env.get("height", 0))
        self.welcome = welcome
        return welcome

    def _observation(self) -> Observation:
        msg = self._expect(P.OBSERVATION)
        frame = P.decode_frame(msg.header, msg.blob)
        if self.welcome:
            env = self.env
            if (msg.header.get("width"), msg.header.get("height")) != (env["width"], env["height"]):
                raise P.ProtocolError(
                    f"bad frame: {msg.header.get('width')}x{msg.header.get('height')}, but the Welcome "
                    f"declared {env['width']}x{env['height']}"
                )
        return Observation(msg.header, frame)

    def reset(self, seed: Optional[int] = None) -> Observation:
        self.send(P.RESET, {"seed": seed})
        return self._observation()

    def step(self, action: Any) -> Observation:
        self.send(P.STEP, {"action": action})
        return self._observation()

    def bye(self, reason: str = "done") -> None:
        try:
            self.send(P.BYE, {"reason": reason})
        except OSError:
            pass
        self.close()

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass

    def __enter__(self) -> "GameClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
