"""Thousands of random and mutated messages against one live server: it must answer each bad
one with an Error (then close) or a close, answer each good one, and stay up.

Messages come in two kinds. *Framed* ones have a correct length prefix (random tags, random
JSON or bytes as header, random blobs, valid messages with bytes flipped after the prefix);
after each, the client sends a probe (a Reset, or a Hello before the handshake) so it knows
when the server has dealt with the message: the server reads exactly one frame, so the probe
is the next thing it reads. *Terminal* ones can break the framing (random bytes, a changed or
cut length prefix); after one the client half-closes and reads until the server closes.
"""

from __future__ import annotations

import json
import random
import socket
import struct
import time
from typing import Any, List, Optional

from conftest import running
from gymnasium import spaces
from toyenvs import ToyEnv
from wire import GAME_HELLO, frame

from octorm_env import protocol as P
from octorm_env.client import GameClient

KEYS = ["action", "seed", "protocol", "version", "token", "client", "reason", "code", "message", "frame_index", "", "x"]
TOTAL = 10_000


def _value(rng: random.Random, depth: int = 0) -> Any:
    r = rng.random()
    if depth > 2 or r < 0.45:
        return rng.choice(
            [
                0, 1, 2, 3, -1, 7, 2**31, 2**32, 2**63, 2**64 - 1, 2**64, -(2**70), 10**30,
                0.5, 1.0, -0.0, 1e300, True, False, None, "", "game", "1", "ALE/Pong-v5", "\u00e9\u4e2d",
                "\ud800", float("nan"), float("inf"),
            ]
        )
    if r < 0.7:
        return [_value(rng, depth + 1) for _ in range(rng.randrange(0, 5))]
    return {rng.choice(KEYS): _value(rng, depth + 1) for _ in range(rng.randrange(0, 4))}


def _header(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.75:
        obj = {rng.choice(KEYS): _value(rng) for _ in range(rng.randrange(0, 4))}
        if rng.random() < 0.3:
            obj["action"] = rng.choice([0, 1, 2, [0], [1, 0], 3, -1, True, 1.5])
        if rng.random() < 0.2:
            obj = dict(GAME_HELLO, **obj)
        return json.dumps(obj, separators=(",", ":")).encode("utf-8", "surrogatepass")
    if r < 0.85:
        return json.dumps(_value(rng)).encode("utf-8", "surrogatepass")
    if r < 0.93:
        return rng.choice([b"", b"{", b"}", b"{}{}", b"nul", b"{\"a\":}", b"\xff\xfe", b"{\"a\":1,}", b"[" * 2000, b" {} "])
    return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))


def _valid(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.4:
        return P.encode(P.STEP, {"action": rng.randrange(3)})
    if r < 0.6:
        return P.encode(P.RESET, {"seed": rng.choice([None, rng.randrange(2**64)])})
    if r < 0.8:
        return P.encode(P.HEARTBEAT, {})
    if r < 0.9:
        return P.encode(P.STEP, {"action": rng.randrange(3), "unknown": [1, {"x": None}]})
    return P.encode(P.RESET, {})


def _framed(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.3:
        return _valid(rng)
    if r < 0.65:
        tag = rng.choice([1, 2, 3, 4, 4, 5, 5, 5, 6, 7, 7, 8, 0, 9, 255])
        blob = b"" if rng.random() < 0.8 else bytes(rng.randrange(256) for _ in range(rng.randrange(1, 20)))
        return frame(tag, _header(rng), blob)
    data = bytearray(_valid(rng))
    for _ in range(rng.randrange(1, 4)):
        data[rng.randrange(4, len(data))] = rng.randrange(256)
    return bytes(data)


def _terminal(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.35:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 64)))
    data = bytearray(_valid(rng) if rng.random() < 0.5 else _framed(rng))
    if r < 0.6:
        return bytes(data[: rng.randrange(0, len(data))])
    if r < 0.8:
        data[rng.randrange(0, 4)] = rng.randrange(256)
        return bytes(data)
    return bytes(data) + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 12)))


class _Conn:
    """One fuzzing connection, and the checks on what comes back."""

    def __init__(self, address: Any) -> None:
        self.sock = socket.create_connection(address, timeout=5)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.open = True
        self.next_index = 0

    def recv(self) -> Optional[P.Message]:
        """The next message, or None once the server has closed."""
        try:
            return P.read_message(self.sock, deadline=time.monotonic() + 5)
        except (P.ConnectionClosed, ConnectionResetError, BrokenPipeError):
            return None

    def observation(self, msg: Optional[P.Message]) -> None:
        assert msg is not None and msg.tag == P.OBSERVATION, msg
        assert msg.header["frame_index"] == self.next_index
        self.next_index += 1
        P.decode_frame(msg.header, msg.blob)

    def after_error(self, msg: P.Message) -> None:
        """An Error must be the server's last word."""
        assert msg.header.get("code") in P.ERROR_CODES and msg.header.get("message"), msg.header
        assert msg.header["code"] in ("bad_request", "not_ready", "version_mismatch", "bad_token"), msg.header
        rest = self.recv()
        assert rest is None, f"{rest} after an Error"
        self.close()

    def send(self, data: bytes) -> bool:
        try:
            self.sock.sendall(data)
            return True
        except (BrokenPipeError, ConnectionResetError):
            self.close()
            return False

    def close(self) -> None:
        self.open = False
        self.sock.close()


def _terminal_exchange(conn: _Conn, data: bytes) -> None:
    if not conn.send(data):
        return
    try:
        conn.sock.shutdown(socket.SHUT_WR)
    except OSError:
        conn.close()
        return
    while True:
        msg = conn.recv()
        if msg is None:
            conn.close()
            return
        if msg.tag == P.ERROR:
            conn.after_error(msg)
            return
        assert msg.tag in (P.OBSERVATION, P.WELCOME, P.BYE), msg


def test_the_server_survives_random_and_mutated_messages():
    rng = random.Random(20240611)
    env = ToyEnv(action_space=spaces.Discrete(3), height=4, width=5, episode_len=10_000)
    started = time.monotonic()
    with running(env, idle_timeout=5.0) as srv:
        sent = connections = errors = closes = 0
        while sent < TOTAL:
            conn = _Conn(srv.address)
            connections += 1
            if rng.random() < 0.25:
                # Before the handshake: the first message is the fuzz.
                terminal = rng.random() < 0.3
                data = _terminal(rng) if terminal else _framed(rng)
                sent += 1
                if terminal:
                    _terminal_exchange(conn, data)
                    continue
                if conn.send(data + P.encode(P.HELLO, GAME_HELLO)):
                    msg = conn.recv()
                    if msg is None:
                        closes += 1
                    elif msg.tag == P.ERROR:
                        errors += 1
                        conn.after_error(msg)
                    else:
                        assert msg.tag == P.WELCOME, msg
                conn.close()
                continue
            # After the handshake and a Reset, until the server closes.
            assert conn.send(P.encode(P.HELLO, GAME_HELLO) + P.encode(P.RESET, {"seed": 1}))
            welcome = conn.recv()
            assert welcome is not None and welcome.tag == P.WELCOME
            conn.observation(conn.recv())
            while conn.open and sent < TOTAL:
                sent += 1
                if rng.random() < 0.08:
                    _terminal_exchange(conn, _terminal(rng))
                    break
                data = _framed(rng)
                tag = data[4]
                if not conn.send(data + P.encode(P.RESET, {})):
                    break
                msg = conn.recv()
                if msg is None:
                    closes += 1
                    conn.close()
                    break
                if msg.tag == P.ERROR:
                    errors += 1
                    conn.after_error(msg)
                    break
                conn.observation(msg)
                if tag in (P.RESET, P.STEP):
                    # The fuzz was a good Reset or Step: its answer came first, then the
                    # probe's (or an Error, for a Step the probe's Reset cannot rescue).
                    second = conn.recv()
                    if second is not None and second.tag == P.ERROR:
                        conn.after_error(second)
                        break
                    conn.observation(second)
            if conn.open:
                conn.close()
        # The server is up, stayed sane, and a normal client works.
        with GameClient(srv.address) as c:
            c.reset(seed=3)
            for _ in range(5):
                c.step(1)
            c.bye()
        time.sleep(0.05)
        internal: List[str] = [line for line in srv.logs if "internal error" in line]
        assert not internal, internal[:5]
    elapsed = time.monotonic() - started
    assert sent == TOTAL
    assert errors > TOTAL // 4 and connections > 100, (errors, closes, connections)
    assert elapsed < 60, elapsed


def test_oversized_and_huge_declared_messages_cost_nothing():
    """A peer announcing 32 MiB and sending a few bytes, then going quiet: the server waits
    (bounded by the idle timeout) without allocating, and serves the next client."""
    with running(ToyEnv, idle_timeout=0.3) as srv:
        s = socket.create_connection(srv.address, timeout=5)
        s.sendall(struct.pack("<I", P.MAX_MESSAGE_BYTES) + b"\x01\x02\x00\x00\x00{}")
        msg = P.read_message(s, deadline=time.monotonic() + 5)
        assert msg.tag == P.BYE
        s.close()
        with GameClient(srv.address) as c:
            c.reset()
