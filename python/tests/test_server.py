"""The server over real sockets: the handshake, every refusal, actions, seeds, environment
failures and connections that end badly."""

from __future__ import annotations

import socket
import struct
import threading
import time

import gymnasium
import numpy as np
import pytest
from conftest import running
from gymnasium import spaces
from toyenvs import ToyEnv
from wire import GAME_HELLO, HK_HELLO, connect, expect_closed, expect_error, frame, recv, session

from octorm_env import protocol as P
from octorm_env.client import GameClient
from octorm_env.server import GameServer, describe_action_space, is_loopback, parse_address, serve


def _hello(sock: socket.socket, header: dict) -> None:
    sock.sendall(P.encode(P.HELLO, header))


# -- the handshake ----------------------------------------------------------------------------


def test_welcome_declares_the_game():
    with running(lambda: ToyEnv(height=6, width=8)) as srv:
        with GameClient(srv.address) as c:
            w = c.welcome
            assert w["protocol"] == "game" and w["version"] == 1
            assert w["server"] == f"octorm_env 0.1.0 (gymnasium {gymnasium.__version__})"
            assert w["env"] == {
                "name": "ToyEnv",
                "action_space": {"type": "discrete", "n": 3, "names": ["0", "1", "2"]},
                "width": 8,
                "height": 6,
                "encoding": "rgb8",
                "fps": None,
                "lives": False,
                "objects": [],
                "max_episode_steps": None,
            }


def test_a_hollow_knight_trainer_is_refused_naming_both_protocols():
    with running(ToyEnv) as srv:
        s = connect(srv.address)
        _hello(s, HK_HELLO)
        text = expect_error(s, "version_mismatch")
        assert 'this server speaks the octorm game protocol (protocol "game")' in text
        assert "a Hollow Knight trainer connected" in text


def test_another_protocol_name_is_refused():
    with running(ToyEnv) as srv:
        s = connect(srv.address)
        _hello(s, dict(GAME_HELLO, protocol="hollow_knight"))
        assert 'asked for protocol "hollow_knight"' in expect_error(s, "version_mismatch")


def test_another_version_is_refused_naming_both():
    with running(ToyEnv) as srv:
        s = connect(srv.address)
        _hello(s, dict(GAME_HELLO, version=2, client="octorm 9.9"))
        text = expect_error(s, "version_mismatch")
        assert text == "`octorm 9.9` speaks game protocol version 2, this server speaks version 1"
        s = connect(srv.address)
        _hello(s, dict(GAME_HELLO, version="1"))
        assert "`version` must be an integer" in expect_error(s, "bad_request")


def test_tokens():
    with running(ToyEnv, token="s3cret") as srv:
        s = connect(srv.address)
        _hello(s, dict(GAME_HELLO, token="wrong", client="octorm 0.1.0"))
        assert expect_error(s, "bad_token") == "the token from `octorm 0.1.0` does not match this server's token"
        s = connect(srv.address)
        _hello(s, {k: v for k, v in GAME_HELLO.items() if k != "token"})
        expect_error(s, "bad_token")
        s = connect(srv.address)
        _hello(s, dict(GAME_HELLO, token=7))
        assert "`token` must be a string" in expect_error(s, "bad_request")
        with GameClient(srv.address, token="s3cret") as c:
            assert c.reset().frame_index == 0
    # Without a server token any token is accepted.
    with running(ToyEnv) as srv:
        with GameClient(srv.address, token="anything") as c:
            c.reset()


def test_no_token_off_loopback_is_refused_before_listening():
    for address in ("0.0.0.0:0", ":0", "192.0.2.1:0", "example.com:7800"):
        with pytest.raises(ValueError, match="a token is required to listen off loopback") as e:
            GameServer(ToyEnv, address)
        assert "token=" in str(e.value) and "--token-file" in str(e.value)
    server = GameServer(ToyEnv, "0.0.0.0:0", token="t", log=lambda _: None)
    server.close()
    server = GameServer(ToyEnv, "localhost:0", log=lambda _: None)
    assert server.address[0] == "127.0.0.1"
    server.close()
    assert is_loopback("127.8.9.10") and is_loopback("::1") and is_loopback("LOCALHOST")
    assert not is_loopback("0.0.0.0") and not is_loopback("10.0.0.1") and not is_loopback("")


def test_ipv6_loopback_needs_no_token():
    try:
        server = GameServer(ToyEnv, "[::1]:0", log=lambda _: None)
    except OSError:
        pytest.skip("no IPv6 loopback here")
    try:
        assert server.address_text.startswith("[::1]:")
    finally:
        server.close()


def test_addresses_are_parsed_strictly():
    assert parse_address("127.0.0.1:7800") == ("127.0.0.1", 7800)
    assert parse_address("[::1]:0") == ("::1", 0)
    for bad in ("127.0.0.1", "127.0.0.1:x", "127.0.0.1:70000", "::1:80", 7800):
        with pytest.raises(ValueError):
            parse_address(bad)  # type: ignore[arg-type]


def test_first_message_must_be_a_hello():
    with running(ToyEnv) as srv:
        s = connect(srv.address)
        s.sendall(P.encode(P.RESET, {"seed": None}))
        assert expect_error(s, "bad_request") == "expected Hello, got Reset"
        s = connect(srv.address)
        s.sendall(frame(1, b"not json"))
        assert expect_error(s, "bad_request").startswith("unreadable Hello: malformed Hello header")
        # Heartbeats before the Hello are ignored; a Bye before it closes quietly.
        s = connect(srv.address)
        s.sendall(P.encode(P.HEARTBEAT, {}) + P.encode(P.HELLO, GAME_HELLO))
        assert recv(s).tag == P.WELCOME
        s.close()
        s = connect(srv.address)
        s.sendall(P.encode(P.BYE, {"reason": "changed my mind"}))
        expect_closed(s)


@pytest.mark.parametrize(
    "data, text",
    [
        (frame(99, b"{}"), "unknown message tag 99"),
        (struct.pack("<I", P.MAX_MESSAGE_BYTES + 1) + b"\x01" * 100, "over the limit of 33554432 bytes"),
        (struct.pack("<I", 3) + b"abc", "shorter than the 5-byte minimum"),
        (frame(1, b"{}", h=50), "header length 50 overruns"),
        (frame(1, b'{"version":NaN}'), "NaN is not a JSON number"),
        (frame(1, b"{}", b"blob"), "Hello carries a 4-byte blob"),
    ],
)
def test_undecodable_first_messages(data, text):
    with running(ToyEnv) as srv:
        s = connect(srv.address)
        s.sendall(data)
        assert text in expect_error(s, "bad_request")
        # ... and the server goes on.
        with GameClient(srv.address) as c:
            c.reset()


def test_a_truncated_message_is_reported_when_the_stream_ends():
    with running(ToyEnv) as srv:
        s, _ = session(srv.address)
        s.sendall(P.encode(P.RESET, {"seed": 1})[:-4])
        s.shutdown(socket.SHUT_WR)
        assert expect_error(s, "bad_request") == "message truncated: expected 15 bytes, got 11"
        s = connect(srv.address)
        s.sendall(b"\x05\x00")
        s.shutdown(socket.SHUT_WR)
        assert "message truncated: expected 4 bytes, got 2" in expect_error(s, "bad_request")


@pytest.mark.parametrize(
    "data, text",
    [
        (frame(5, b'{"action":1}', b"xyz"), "Step carries a 3-byte blob, but only an Observation carries one"),
        (frame(5, b'{"action":NaN}'), "malformed Step header: NaN is not a JSON number"),
        (frame(5, b'{"action":Infinity}'), "malformed Step header"),
        (frame(5, b'{"action":1e400}'), "is not finite"),
        (frame(5, b'{"action":1,"action":1}'), "duplicate field `action`"),
        (frame(4, b"null"), "malformed Reset header: expected a JSON object"),
        (frame(5, b"{}"), "missing field `action`"),
        (frame(1, P.dump_header(GAME_HELLO)), "unexpected Hello message"),
        (frame(6, b'{"frame_index":0}', b"\x00" * 3), "unexpected Observation message"),
        (frame(2, b"{}"), "unexpected Welcome message"),
        (frame(12, b"{}"), "unknown message tag 12"),
    ],
)
def test_bad_messages_in_a_session(data, text):
    with running(ToyEnv) as srv:
        s, _ = session(srv.address)
        s.sendall(P.encode(P.RESET, {}))
        assert recv(s).tag == P.OBSERVATION
        s.sendall(data)
        assert text in expect_error(s, "bad_request")


def test_heartbeats_are_ignored_and_bye_closes_quietly():
    with running(ToyEnv) as srv:
        s, _ = session(srv.address)
        hb = P.encode(P.HEARTBEAT, {})
        s.sendall(hb + P.encode(P.RESET, {"seed": 3}) + hb + hb + P.encode(P.STEP, {"action": 1}) + hb)
        assert recv(s).header["frame_index"] == 0
        assert recv(s).header["frame_index"] == 1
        s.sendall(P.encode(P.BYE, {"reason": "done"}))
        expect_closed(s)
        time.sleep(0.05)
        assert any("closed with Bye (done)" in line for line in srv.logs), srv.logs


def test_an_error_from_the_trainer_closes_and_is_logged():
    with running(ToyEnv) as srv:
        s, _ = session(srv.address)
        s.sendall(P.encode(P.ERROR, {"code": "bad_request", "message": "frame size differs"}))
        expect_closed(s)
        time.sleep(0.05)
        assert any("frame size differs" in line for line in srv.logs), srv.logs


# -- resets and steps -------------------------------------------------------------------------


def test_observations_carry_the_documented_fields():
    with running(lambda: ToyEnv(episode_len=3)) as srv:
        with GameClient(srv.address) as c:
            o = c.reset(seed=1)
            assert o.header == {
                "frame_index": 0,
                "width": 8,
                "height": 6,
                "encoding": "rgb8",
                "reward": 0.0,
                "terminated": False,
                "truncated": False,
            }
            o1, o2, o3 = c.step(0), c.step(1), c.step(2)
            assert [o.reward for o in (o1, o2, o3)] == [1.0, 2.0, 3.0]
            assert [o.frame_index for o in (o1, o2, o3)] == [1, 2, 3]
            assert isinstance(o1.header["reward"], float)
            assert (o2.terminated, o3.terminated, o3.truncated) == (False, True, False)
            # A new episode on the same connection continues the frame count.
            assert c.reset().frame_index == 4


def test_step_before_reset_and_after_the_end_are_not_ready():
    with running(lambda: ToyEnv(episode_len=2)) as srv:
        s, _ = session(srv.address)
        s.sendall(P.encode(P.STEP, {"action": 0}))
        assert "before the first Reset" in expect_error(s, "not_ready")
        s, _ = session(srv.address)
        s.sendall(P.encode(P.RESET, {}) + P.encode(P.STEP, {"action": 0}) + P.encode(P.STEP, {"action": 0}))
        assert [recv(s).header["terminated"] for _ in range(3)] == [False, False, True]
        s.sendall(P.encode(P.STEP, {"action": 0}))
        assert "after the episode ended" in expect_error(s, "not_ready")
    with running(lambda: ToyEnv(episode_len=1, truncate=True)) as srv:
        s, _ = session(srv.address)
        s.sendall(P.encode(P.RESET, {}) + P.encode(P.STEP, {"action": 0}))
        recv(s)
        assert recv(s).header["truncated"] is True
        s.sendall(P.encode(P.STEP, {"action": 0}))
        expect_error(s, "not_ready")


def test_each_connection_starts_with_a_reset():
    env = ToyEnv(episode_len=100)
    with running(env) as srv:
        with GameClient(srv.address) as c:
            c.reset()
            c.step(0)
        with GameClient(srv.address) as c:
            with pytest.raises(P.PeerError, match="not_ready"):
                c.step(0)


@pytest.mark.parametrize("seed", [0, 7, 2**32, 2**64 - 1])
def test_the_same_seed_gives_the_same_frames(seed):
    env = ToyEnv(episode_len=100)
    with running(env) as srv:
        with GameClient(srv.address) as c:
            a = [c.reset(seed=seed).frame] + [c.step(1).frame for _ in range(3)]
            b = [c.reset(seed=seed).frame] + [c.step(1).frame for _ in range(3)]
            other = c.reset(seed=seed ^ 1).frame
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], other)
    assert env.seeds[-3:] == [seed, seed, seed ^ 1]


def test_a_reset_without_a_seed_continues_the_stream():
    env = ToyEnv()
    with running(env) as srv:
        with GameClient(srv.address) as c:
            a = c.reset(seed=5).frame
            b = c.reset().frame
            c.send(P.RESET, {})
            c._observation()
    assert not np.array_equal(a, b)
    assert env.seeds[-3:] == [5, None, None]


@pytest.mark.parametrize("seed", [-1, 2**64, 1.0, 7.5, True, False, "7", [7], {"s": 1}])
def test_bad_seeds_are_bad_requests_naming_seed(seed):
    with running(ToyEnv) as srv:
        s, _ = session(srv.address)
        s.sendall(P.encode(P.RESET, {"seed": seed}))
        text = expect_error(s, "bad_request")
        assert "`seed`" in text and "0..2^64" in text


# -- actions ----------------------------------------------------------------------------------


def _refused_action(srv, action) -> str:
    s, _ = session(srv.address)
    s.sendall(P.encode(P.RESET, {}))
    recv(s)
    s.sendall(P.encode(P.STEP, {"action": action}))
    text = expect_error(s, "bad_request")
    assert "`action`" in text
    return text


@pytest.mark.parametrize(
    "action, why",
    [
        (3, "out of range"),
        (-1, "out of range"),
        (True, "a boolean"),
        (1.0, "a number, not an integer"),
        ("1", "a string"),
        ([1], "an array"),
        (None, "null"),
        ({"a": 1}, "an object"),
    ],
)
def test_discrete_actions_are_checked_strictly(action, why):
    with running(ToyEnv) as srv:
        text = _refused_action(srv, action)
        assert "an integer in 0..3" in text and why in text


def test_discrete_start_is_added_back():
    env = ToyEnv(action_space=spaces.Discrete(3, start=5))
    with running(env) as srv:
        with GameClient(srv.address) as c:
            assert c.env["action_space"] == {"type": "discrete", "n": 3, "names": ["0", "1", "2"]}
            c.reset()
            c.step(0)
            c.step(2)
    assert env.actions == [5, 7] and all(type(a) is int for a in env.actions)


@pytest.mark.parametrize(
    "action, why",
    [
        (1, "not a list"),
        ([1, 0], "2 elements, not 3"),
        ([1, 0, 1, 0], "4 elements, not 3"),
        ([1, 0, 2], "action[2] = 2 is out of range 0..2"),
        ([1, -1, 0], "out of range"),
        ([True, 0, 1], "action[0] is a boolean"),
        ([1.0, 0, 1], "action[0] is a number, not an integer"),
        ([1, "0", 1], "action[1] is a string"),
        ([1, None, 1], "null"),
    ],
)
def test_multi_binary_actions_are_checked_strictly(action, why):
    with running(lambda: ToyEnv(action_space=spaces.MultiBinary(3))) as srv:
        text = _refused_action(srv, action)
        assert "a list of 3 integers, each 0 or 1" in text and why in text


def test_multi_binary_actions_reach_the_env_as_arrays():
    env = ToyEnv(action_space=spaces.MultiBinary(3))
    with running(env) as srv:
        with GameClient(srv.address) as c:
            assert c.env["action_space"] == {"type": "multi_binary", "n": 3, "names": ["0", "1", "2"]}
            c.reset()
            c.step([1, 0, 1])
    (a,) = env.actions
    assert a.dtype == env.action_space.dtype and a.tolist() == [1, 0, 1]
    assert env.action_space.contains(a)


@pytest.mark.parametrize(
    "action, why",
    [
        (0, "not a list"),
        ([0], "1 elements, not 2"),
        ([0, 1, 0], "3 elements, not 2"),
        ([2, 0], "action[0] = 2 is out of range 0..2"),
        ([0, 3], "action[1] = 3 is out of range 0..3"),
        ([0, -1], "out of range"),
        ([False, 1], "a boolean"),
        ([0, 1.5], "a number"),
    ],
)
def test_multi_discrete_actions_are_checked_strictly(action, why):
    with running(lambda: ToyEnv(action_space=spaces.MultiDiscrete([2, 3]))) as srv:
        text = _refused_action(srv, action)
        assert "a list of 2 integers" in text and "nvec [2, 3]" in text and why in text


def test_multi_discrete_start_is_added_back():
    space = spaces.MultiDiscrete([2, 3], start=[10, -1])
    env = ToyEnv(action_space=space)
    with running(env) as srv:
        with GameClient(srv.address) as c:
            assert c.env["action_space"] == {"type": "multi_discrete", "nvec": [2, 3], "names": ["0", "1"]}
            c.reset()
            c.step([1, 0])
            c.step([0, 2])
    assert [a.tolist() for a in env.actions] == [[11, -1], [10, 1]]
    assert all(space.contains(a) for a in env.actions)


@pytest.mark.parametrize(
    "space, text",
    [
        (spaces.Box(-1, 1, (2,)), "Box"),
        (spaces.Tuple([spaces.Discrete(2), spaces.Discrete(2)]), "Tuple"),
        (spaces.Dict({"a": spaces.Discrete(2)}), "Dict"),
        (spaces.MultiBinary([2, 2]), "MultiBinary"),
        (spaces.MultiBinary(33), "MultiBinary"),
        (spaces.Discrete(1025), "1025 actions"),
        (spaces.MultiDiscrete([[2, 2], [2, 2]]), "MultiDiscrete"),
        (spaces.MultiDiscrete([64, 32]), "2048 combinations"),
        (spaces.MultiDiscrete([2] * 33), "MultiDiscrete"),
    ],
)
def test_unsupported_action_spaces_are_refused_at_start(space, text):
    with pytest.raises(ValueError, match="is not supported|combinations|actions;") as e:
        GameServer(lambda: ToyEnv(action_space=space), log=lambda _: None)
    assert text in str(e.value) and "the game protocol carries" in str(e.value)


def test_action_names_come_from_the_game_where_it_has_them():
    class Named(ToyEnv):
        def get_action_meanings(self):
            return ["NOOP", "UP", "DOWN"]

    assert describe_action_space(Named()).names == ["NOOP", "UP", "DOWN"]

    class WrongCount(ToyEnv):
        def get_action_meanings(self):
            return ["NOOP"]

    assert describe_action_space(WrongCount()).names == ["0", "1", "2"]

    class Raises(ToyEnv):
        def get_action_meanings(self):
            raise RuntimeError("no")

    assert describe_action_space(Raises()).names == ["0", "1", "2"]


# -- frames -----------------------------------------------------------------------------------


def test_frames_from_render_or_observation():
    def frames(**kw):
        with running(lambda: ToyEnv(**{k: v for k, v in kw.items() if k != "frames"}), frames=kw.get("frames", "auto")) as srv:
            with GameClient(srv.address) as c:
                return c.reset(seed=4).frame, c.step(0).frame

    obs_frames = frames(frames="observation")
    render_frames = frames(frames="render")
    auto_frames = frames()
    for o, r, a in zip(obs_frames, render_frames, auto_frames):
        np.testing.assert_array_equal(r, 255 - o)
        np.testing.assert_array_equal(a, r)  # auto prefers render
    # Without rgb_array rendering, auto falls back to the image observation.
    for o, n in zip(obs_frames, frames(render_mode=None)):
        np.testing.assert_array_equal(n, o)
    # A Dict observation with one image entry, and grey observations expanded to RGB.
    for o, d in zip(obs_frames, frames(render_mode=None, obs="dict")):
        np.testing.assert_array_equal(d, o)
    for kind in ("grey", "grey2d"):
        for o, g in zip(obs_frames, frames(render_mode=None, obs=kind)):
            np.testing.assert_array_equal(g, np.repeat(o[:, :, :1], 3, axis=2))


@pytest.mark.parametrize(
    "kwargs, frames, text",
    [
        ({"render_mode": None, "obs": "vector"}, "auto", "render_mode is None"),
        ({"render_mode": None, "obs": "dict2"}, "auto", "is not an image"),
        ({"render_mode": None}, "render", "render_mode is None"),
        ({"obs": "vector"}, "observation", "is not an image"),
    ],
)
def test_no_frames_is_refused_at_start(kwargs, frames, text):
    with pytest.raises(ValueError) as e:
        GameServer(lambda: ToyEnv(**kwargs), frames=frames, log=lambda _: None)
    assert text in str(e.value) and 'render_mode="rgb_array"' in str(e.value)


def test_png_frames_match_rgb8_frames():
    got = {}
    for encoding in ("rgb8", "png"):
        with running(ToyEnv, encoding=encoding) as srv:
            with GameClient(srv.address) as c:
                assert c.env["encoding"] == encoding
                o = c.reset(seed=9)
                s = c.step(2)
                assert o.header["encoding"] == encoding
                got[encoding] = (o.frame, s.frame)
    for a, b in zip(got["rgb8"], got["png"]):
        np.testing.assert_array_equal(a, b)


# -- environment failures ---------------------------------------------------------------------


def test_an_env_whose_step_raises():
    env = ToyEnv(step_raises_at=2, episode_len=10)
    with running(env) as srv:
        with GameClient(srv.address) as c:
            c.reset()
            c.step(0)
            with pytest.raises(P.PeerError) as e:
                c.step(0)
            assert e.value.code == "env_error"
            assert e.value.message == "the environment's step raised ValueError: boom in step"
            expect_closed(c.sock)
        # The next connection's Reset resets the env, and it works again.
        with GameClient(srv.address) as c:
            assert c.reset().frame_index == 0
            c.step(0)
        time.sleep(0.05)
        assert any("env_error" in line and "boom" in line for line in srv.logs), srv.logs


def test_an_env_whose_reset_keeps_raising():
    env = ToyEnv(resets_ok=1)  # the startup reset works, every later one raises
    with running(env) as srv:
        for _ in range(2):
            with GameClient(srv.address) as c:
                with pytest.raises(P.PeerError) as e:
                    c.reset()
                assert e.value.code == "env_error"
                assert "reset raised RuntimeError: the game crashed while resetting" in e.value.message


@pytest.mark.parametrize(
    "reward, text",
    [
        (float("nan"), "the reward is nan"),
        (float("inf"), "the reward is inf"),
        (-np.inf, "the reward is -inf"),
        (1e39, "does not fit a 32-bit float"),
        ("1", "is not a number"),
        (None, "is not a number"),
        (np.array([1.0, 2.0]), "is not a number"),
    ],
)
def test_a_non_finite_or_non_numeric_reward_is_an_env_error(reward, text):
    with running(lambda: ToyEnv(reward=lambda t: reward)) as srv:
        with GameClient(srv.address) as c:
            c.reset()
            with pytest.raises(P.PeerError) as e:
                c.step(0)
            assert e.value.code == "env_error" and text in e.value.message


def test_numpy_rewards_and_flags_are_accepted():
    with running(lambda: ToyEnv(reward=lambda t: np.float32(0.5) if t == 1 else np.int64(2))) as srv:
        with GameClient(srv.address) as c:
            c.reset()
            assert c.step(0).reward == 0.5
            assert c.step(0).reward == 2.0


def test_a_frame_of_another_size_or_dtype_is_an_env_error():
    for kwargs, text in (
        ({"resize_at": 2}, "the frame is 8x7, but the Welcome declared 8x6"),
        ({"float_frame_at": 1}, "dtype float32, not uint8"),
    ):
        with running(lambda: ToyEnv(**kwargs)) as srv:
            with GameClient(srv.address) as c:
                c.reset()
                with pytest.raises(P.PeerError) as e:
                    for _ in range(3):
                        c.step(0)
                assert e.value.code == "env_error" and text in e.value.message


def test_lives():
    with running(lambda: ToyEnv(lives=3, episode_len=10)) as srv:
        with GameClient(srv.address) as c:
            assert c.env["lives"] is True
            assert c.reset().lives == 3
            assert [c.step(0).lives for _ in range(4)] == [3, 2, 2, 1]
    with running(lambda: ToyEnv(lives=3, drop_lives_at=2)) as srv:
        with GameClient(srv.address) as c:
            c.reset()
            c.step(0)
            with pytest.raises(P.PeerError) as e:
                c.step(0)
            assert e.value.code == "env_error" and "info['lives']" in e.value.message


# -- connections ------------------------------------------------------------------------------


def test_a_client_that_disappears_mid_episode_then_another_works():
    with running(lambda: ToyEnv(episode_len=1000)) as srv:
        c = GameClient(srv.address)
        c.reset()
        c.step(1)
        c.close()  # no Bye
        c = GameClient(srv.address)
        c.reset()
        c.step(1)
        # A reset (RST) instead of a close, mid-message.
        c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        c.sock.sendall(P.encode(P.STEP, {"action": 1})[:7])
        c.close()
        # A client that sends a Step and goes away before reading the answer.
        c = GameClient(srv.address)
        c.reset()
        c.send(P.STEP, {"action": 0})
        c.close()
        with GameClient(srv.address) as c:
            assert c.reset().frame_index == 0
            assert c.step(2).frame_index == 1
        time.sleep(0.05)
        assert any("without a Bye" in line or "connection lost" in line or "truncated" in line for line in srv.logs)


def test_idle_timeout_closes_with_a_bye_and_heartbeats_do_not_extend_it():
    with running(ToyEnv, idle_timeout=0.3) as srv:
        s, _ = session(srv.address)
        start = time.monotonic()
        for _ in range(10):
            try:
                s.sendall(P.encode(P.HEARTBEAT, {}))
            except OSError:
                break
            time.sleep(0.05)
        msg = recv(s)
        assert msg.tag == P.BYE and "no message for 0.3 s" in msg.header["reason"]
        assert 0.25 <= time.monotonic() - start < 2.0
        expect_closed(s)
        # A connection that never sends its Hello is closed as well.
        s = connect(srv.address)
        assert recv(s).tag == P.BYE
        s.close()
        with GameClient(srv.address) as c:
            c.reset()
        assert sum("no message for 0.3 s" in line for line in srv.logs) == 2


def test_a_slow_trickle_does_not_outlast_the_deadline():
    with running(ToyEnv, idle_timeout=0.3) as srv:
        s, _ = session(srv.address)
        data = P.encode(P.RESET, {"seed": 1})
        start = time.monotonic()
        try:
            for b in data:
                s.sendall(bytes((b,)))
                time.sleep(0.05)
        except OSError:
            pass
        msg = recv(s)
        s.close()
        assert msg.tag == P.BYE
        assert time.monotonic() - start < 1.0


def test_one_client_at_a_time():
    with running(lambda: ToyEnv(episode_len=100)) as srv:
        a = GameClient(srv.address)
        a.reset()
        # A second connection waits in the backlog until the first ends.
        b = socket.create_connection(srv.address, timeout=5)
        b.sendall(P.encode(P.HELLO, GAME_HELLO))
        b.settimeout(0.2)
        with pytest.raises(socket.timeout):
            b.recv(1)
        a.step(0)
        a.bye()
        b.settimeout(5)
        assert recv(b).tag == P.WELCOME
        b.close()


def test_fps_paces_observations():
    with running(ToyEnv, fps=20.0) as srv:
        with GameClient(srv.address) as c:
            assert c.env["fps"] == 20.0
            c.reset()
            start = time.monotonic()
            for _ in range(4):
                c.step(0)
            assert time.monotonic() - start >= 0.18


def test_serve_prints_the_port_calls_ready_and_stops_after_max_connections(capsys):
    ports = []
    logs = []
    env = ToyEnv()
    thread = threading.Thread(
        target=serve,
        args=(lambda: env,),
        kwargs=dict(address="127.0.0.1:0", max_connections=2, ready=lambda h, p: ports.append((h, p)), log=logs.append),
    )
    thread.start()
    deadline = time.monotonic() + 5
    while not ports and time.monotonic() < deadline:
        time.sleep(0.01)
    (host, port), = ports
    with GameClient((host, port)) as c:
        c.reset()
    with GameClient((host, port)) as c:
        c.bye()
    thread.join(5)
    assert not thread.is_alive()
    assert f"octorm_env: listening on 127.0.0.1:{port}\n" in capsys.readouterr().out
    assert env.closed  # made by the server, so closed by it
    with pytest.raises(OSError):
        socket.create_connection((host, port), timeout=1)


def test_an_env_instance_is_served_and_left_open():
    env = ToyEnv()
    with running(env) as srv:
        with GameClient(srv.address) as c:
            c.reset()
    assert not env.closed


def test_setting_errors():
    for kwargs in (
        {"frames": "pixels"},
        {"encoding": "jpeg"},
        {"fps": 0},
        {"fps": float("nan")},
        {"idle_timeout": 0},
        {"max_connections": 0},
        {"objects": [1]},
        {"token": 5},
    ):
        with pytest.raises(ValueError):
            GameServer(ToyEnv, **kwargs)
    with pytest.raises(ValueError, match="not a gymnasium.Env"):
        GameServer(lambda: object())


def test_max_episode_steps_comes_from_the_spec_and_truncates():
    if "octorm_env_test/Toy-v0" not in gymnasium.registry:
        gymnasium.register(id="octorm_env_test/Toy-v0", entry_point="toyenvs:ToyEnv", max_episode_steps=3)
    with running(lambda: gymnasium.make("octorm_env_test/Toy-v0", episode_len=100)) as srv:
        with GameClient(srv.address) as c:
            assert c.env["max_episode_steps"] == 3 and c.env["name"] == "octorm_env_test/Toy-v0"
            c.reset()
            assert [c.step(0).truncated for _ in range(3)] == [False, False, True]
            with pytest.raises(P.PeerError, match="not_ready"):
                c.step(0)


def test_a_log_callback_that_raises_does_not_stop_the_server():
    def log(line: str) -> None:
        raise RuntimeError("log is broken")

    with running(ToyEnv, log=log) as srv:
        for _ in range(2):
            s = connect(srv.address)
            s.sendall(P.encode(P.RESET, {}))
            expect_error(s, "bad_request")
        with GameClient(srv.address) as c:
            c.reset()


def test_a_hello_without_version_is_a_bad_request():
    with running(ToyEnv) as srv:
        s = connect(srv.address)
        _hello(s, {"protocol": "game", "token": "", "client": "x"})
        assert "missing field `version`" in expect_error(s, "bad_request")
        # token and client may be left out.
        s = connect(srv.address)
        _hello(s, {"protocol": "game", "version": 1})
        assert recv(s).tag == P.WELCOME
        s.close()
