"""The game server: one Gymnasium environment served over the octorm game protocol.

The server is the side that owns the environment, so it is the side that must survive
everything a trainer (or a stranger) can send: each connection is handled inside one
``try`` that turns any failure into an ``Error`` message and a closed connection, and the
accept loop goes on. Only ``KeyboardInterrupt`` (and SIGTERM, turned into one) stops it.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import math
import numbers
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import gymnasium
import numpy as np
from gymnasium import spaces

from . import __version__
from . import protocol as P

DEFAULT_ADDRESS = "127.0.0.1:7800"
#: A new connection gets at most this long for its whole Hello, so a stranger that connects
#: and says nothing does not hold a one-client server for the full idle timeout.
DEFAULT_HANDSHAKE_TIMEOUT = 10.0
#: After an Error the server reads (and drops) what the peer still sends for this long
#: before it closes, so closing does not reset the connection and destroy the Error unread.
_DRAIN_SECONDS = 0.5
_DRAIN_BYTES = 1 << 20

LogFn = Callable[[str], None]
EnvFactory = Union[Callable[[], gymnasium.Env], gymnasium.Env]


def _stderr_log(line: str) -> None:
    print(f"octorm_env: {line}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# Addresses
# --------------------------------------------------------------------------------------------


def parse_address(address: str) -> Tuple[str, int]:
    """``HOST:PORT`` (``[::1]:7800`` for IPv6) as ``(host, port)``."""
    if not isinstance(address, str) or ":" not in address:
        raise ValueError(f"address must be HOST:PORT (e.g. {DEFAULT_ADDRESS}), got {address!r}")
    host, _, port_text = address.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        raise ValueError(f"an IPv6 address must be in brackets ([::1]:7800), got {address!r}")
    try:
        port = int(port_text, 10)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise ValueError(f"the port of {address!r} is not an integer in 0..65535")
    return host, port


def is_loopback(host: str) -> bool:
    """Only loopback is safe without a token: the token is the one thing between a network
    and an environment that can run arbitrary game code."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# --------------------------------------------------------------------------------------------
# Action spaces
# --------------------------------------------------------------------------------------------


class _Refusal(Exception):
    """Ends the connection with ``Error{code, message}``."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class _EnvFailure(Exception):
    """The environment itself failed; the connection ends with ``Error{env_error}``."""


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _show(value: Any, limit: int = 80) -> str:
    """A received value as JSON, cut short, for an error message."""
    try:
        text = json.dumps(value, separators=(",", ":"))
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass
class ActionSpec:
    """The environment's action space as the Welcome declares it, and the strict check of a
    Step's ``action`` against it (a wrong action must be the trainer's error, never an
    environment exception or a silently clipped value)."""

    kind: str
    n: int = 0
    nvec: List[int] = field(default_factory=list)
    start: Any = 0
    dtype: Any = None
    names: List[str] = field(default_factory=list)

    def welcome(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {"type": self.kind}
        if self.kind == "multi_discrete":
            out["nvec"] = list(self.nvec)
        else:
            out["n"] = self.n
        out["names"] = list(self.names)
        return out

    def expected(self) -> str:
        if self.kind == "discrete":
            return f"an integer in 0..{self.n} (a discrete space of {self.n} actions)"
        if self.kind == "multi_binary":
            return f"a list of {self.n} integers, each 0 or 1 (a multi-binary space of {self.n} keys)"
        return (
            f"a list of {len(self.nvec)} integers, action[i] in 0..nvec[i] "
            f"(a multi-discrete space with nvec {self.nvec})"
        )

    def parse(self, action: Any) -> Any:
        """The environment's action for the wire's ``action``, or ``_Refusal(bad_request)``."""

        def refuse(why: str) -> _Refusal:
            return _Refusal(
                "bad_request",
                f"invalid Step: `action` must be {self.expected()}, got {_show(action)} ({why})",
            )

        if self.kind == "discrete":
            if isinstance(action, bool):
                raise refuse("a boolean, not an integer")
            if not _is_int(action):
                raise refuse(f"{P.json_type(action)}, not an integer")
            if not 0 <= action < self.n:
                raise refuse("out of range")
            return int(self.start) + action
        if not isinstance(action, list):
            raise refuse(f"{P.json_type(action)}, not a list")
        want = self.n if self.kind == "multi_binary" else len(self.nvec)
        if len(action) != want:
            raise refuse(f"{len(action)} elements, not {want}")
        for i, a in enumerate(action):
            if isinstance(a, bool):
                raise refuse(f"action[{i}] is a boolean, not an integer")
            if not _is_int(a):
                raise refuse(f"action[{i}] is {P.json_type(a)}, not an integer")
            high = 2 if self.kind == "multi_binary" else self.nvec[i]
            if not 0 <= a < high:
                raise refuse(f"action[{i}] = {a} is out of range 0..{high}")
        if self.kind == "multi_binary":
            return np.asarray(action, dtype=self.dtype)
        return (np.asarray(action, dtype=np.int64) + np.asarray(self.start, dtype=np.int64)).astype(self.dtype)


def _action_names(env: gymnasium.Env, count: int, discrete: bool) -> List[str]:
    """ALE's meanings, MiniGrid's action enum, or the indices: names are for people and logs,
    so any failure to find them falls back to the indices rather than refusing the game."""
    base = env.unwrapped
    getter = getattr(base, "get_action_meanings", None)
    if callable(getter):
        try:
            names = list(getter())
        except Exception:  # a game's helper failing must not stop the server
            names = []
        if len(names) == count and all(isinstance(x, str) for x in names):
            return names
    actions = getattr(base, "actions", None)
    if discrete and actions is not None:
        try:
            members = sorted(actions, key=lambda m: int(m.value))
            names = [str(m.name) for m in members]
            values = [int(m.value) for m in members]
        except Exception:
            names, values = [], []
        if len(names) == count and values == list(range(count)):
            return names
    return [str(i) for i in range(count)]


def describe_action_space(env: gymnasium.Env) -> ActionSpec:
    """The protocol's view of ``env.action_space``, or ``ValueError`` naming the space."""
    space = env.action_space
    supported = (
        "the game protocol carries Discrete (1..1024 actions), 1-D MultiBinary (1..32 keys) and "
        "1-D MultiDiscrete (1..32 components, each >= 1, at most 1024 combinations) spaces"
    )
    if isinstance(space, spaces.Discrete):
        n = int(space.n)
        if not 1 <= n <= P.MAX_ACTIONS:
            raise ValueError(f"the action space {space} has {n} actions; {supported}")
        return ActionSpec("discrete", n=n, start=int(space.start), names=_action_names(env, n, True))
    if isinstance(space, spaces.MultiBinary):
        shape = tuple(space.shape)
        if len(shape) != 1 or not 1 <= shape[0] <= P.MAX_KEYS:
            raise ValueError(f"the action space {space} (shape {shape}) is not supported; {supported}")
        n = int(shape[0])
        return ActionSpec("multi_binary", n=n, dtype=space.dtype, names=_action_names(env, n, False))
    if isinstance(space, spaces.MultiDiscrete):
        nvec = np.asarray(space.nvec)
        if nvec.ndim != 1 or not 1 <= nvec.size <= P.MAX_KEYS or (nvec < 1).any():
            raise ValueError(f"the action space {space} (nvec shape {nvec.shape}) is not supported; {supported}")
        combos = 1
        for v in nvec.tolist():
            combos *= int(v)
        if combos > P.MAX_ACTIONS:
            raise ValueError(f"the action space {space} has {combos} combinations; {supported}")
        start = np.asarray(getattr(space, "start", np.zeros_like(nvec)))
        return ActionSpec(
            "multi_discrete",
            nvec=[int(v) for v in nvec.tolist()],
            start=start.astype(np.int64).tolist(),
            dtype=space.dtype,
            names=_action_names(env, int(nvec.size), False),
        )
    hint = ""
    if isinstance(space, spaces.Box):
        hint = " (wrap a continuous game in a wrapper that offers a discrete set of actions)"
    raise ValueError(f"the action space {space} is not supported{hint}; {supported}")


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------


def _is_image_box(space: Any) -> bool:
    if not isinstance(space, spaces.Box) or space.dtype != np.uint8:
        return False
    shape = tuple(space.shape)
    return len(shape) == 2 or (len(shape) == 3 and shape[2] in (1, 3))


def _image_key(space: Any) -> Tuple[bool, Optional[str]]:
    """Whether the observation is an image, and the Dict key holding it. A Dict is used only
    where exactly one of ``image``/``pixels`` is an image: guessing between two would be
    serving the wrong pixels without saying so."""
    if _is_image_box(space):
        return True, None
    if isinstance(space, spaces.Dict):
        keys = [k for k in ("image", "pixels") if k in space.spaces and _is_image_box(space.spaces[k])]
        if len(keys) == 1:
            return True, keys[0]
    return False, None


def to_rgb(raw: Any) -> np.ndarray:
    """A frame as ``(H, W, 3)`` C-contiguous uint8 (grey expanded), or ``ValueError`` saying
    what is wrong. No casting: a float frame is a mistake to report, not to guess at."""
    if not isinstance(raw, np.ndarray):
        raise ValueError(f"the frame is a {type(raw).__name__}, not a numpy array")
    if raw.dtype != np.uint8:
        raise ValueError(f"the frame has dtype {raw.dtype}, not uint8")
    if raw.ndim == 2:
        raw = raw[:, :, None]
    if raw.ndim != 3 or raw.shape[2] not in (1, 3):
        raise ValueError(f"the frame has shape {raw.shape}, not (H, W, 3), (H, W, 1) or (H, W)")
    if raw.shape[2] == 1:
        raw = np.repeat(raw, 3, axis=2)
    return np.ascontiguousarray(raw)


# --------------------------------------------------------------------------------------------
# The server
# --------------------------------------------------------------------------------------------


class GameServer:
    """One environment behind a listening socket; see :func:`serve` for the arguments.

    Construction does everything that can be refused (address, token, action space, frames,
    the first reset) so a bad setup fails before anything listens; :meth:`serve_forever`
    then answers connections one at a time until stopped.
    """

    def __init__(
        self,
        make_env: EnvFactory,
        address: str = DEFAULT_ADDRESS,
        token: Optional[str] = None,
        *,
        frames: str = "auto",
        encoding: str = "rgb8",
        fps: Optional[float] = None,
        idle_timeout: Optional[float] = 300.0,
        max_connections: Optional[int] = None,
        log: Optional[LogFn] = None,
        objects: Sequence[str] = (),
        handshake_timeout: Optional[float] = DEFAULT_HANDSHAKE_TIMEOUT,
    ) -> None:
        self._user_log = log or _stderr_log
        host, port = parse_address(address)
        if token is not None and not isinstance(token, str):
            raise ValueError("token must be a string")
        self._token = token or None
        if self._token is None and not is_loopback(host):
            raise ValueError(
                f"a token is required to listen off loopback (address {address!r}): pass "
                "token=... to serve(), or --token-file FILE (or --token T) to `python -m "
                "octorm_env serve`, and set the same env.token / env.token_file on the trainer"
            )
        if frames not in ("auto", "render", "observation"):
            raise ValueError(f"frames must be 'auto', 'render' or 'observation', got {frames!r}")
        if encoding not in ("rgb8", "png"):
            raise ValueError(f"encoding must be 'rgb8' or 'png', got {encoding!r}")
        if fps is not None and (isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not math.isfinite(fps) or fps <= 0):
            raise ValueError(f"fps must be a positive number or None, got {fps!r}")
        for name, value in (("idle_timeout", idle_timeout), ("handshake_timeout", handshake_timeout)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, numbers.Real) or not value > 0):
                raise ValueError(f"{name} must be a positive number of seconds or None, got {value!r}")
        if max_connections is not None and (not _is_int(max_connections) or max_connections < 1):
            raise ValueError(f"max_connections must be a positive integer or None, got {max_connections!r}")
        objects = list(objects)
        if not all(isinstance(o, str) for o in objects):
            raise ValueError("objects must be a list of names (strings)")

        self._encoding = encoding
        self._fps = None if fps is None else float(fps)
        self._idle_timeout = None if idle_timeout is None else float(idle_timeout)
        handshake = self._idle_timeout
        if handshake_timeout is not None:
            handshake = float(handshake_timeout) if handshake is None else min(handshake, float(handshake_timeout))
        self._handshake_timeout = handshake
        self._max_connections = max_connections
        self._stop = threading.Event()
        self._conn_lock = threading.Lock()
        self._conn: Optional[socket.socket] = None
        self._last_sent = 0.0

        self._owns_env = not isinstance(make_env, gymnasium.Env)
        self.env: gymnasium.Env = make_env() if self._owns_env else make_env  # type: ignore[operator]
        if not isinstance(self.env, gymnasium.Env):
            raise ValueError(f"make_env returned a {type(self.env).__name__}, not a gymnasium.Env")
        try:
            self._setup_env(frames, objects)
            self._listener = self._listen(host, port)
        except BaseException:
            self._close_env()
            raise

    def _log(self, line: str) -> None:
        # A failing log callback must not take the server down with it.
        try:
            self._user_log(line)
        except Exception:
            pass

    # -- setup ---------------------------------------------------------------------------

    def _setup_env(self, frames: str, objects: List[str]) -> None:
        env = self.env
        spec = getattr(env, "spec", None)
        self.name = str(spec.id) if spec is not None and getattr(spec, "id", None) else type(env.unwrapped).__name__
        self.actions = describe_action_space(env)
        render_mode = getattr(env, "render_mode", None)
        obs_space = env.observation_space
        is_image, key = _image_key(obs_space)
        if frames == "auto":
            source = "render" if render_mode == "rgb_array" else ("observation" if is_image else None)
        elif frames == "render":
            source = "render" if render_mode == "rgb_array" else None
        else:
            source = "observation" if is_image else None
        if source is None:
            raise ValueError(
                f"cannot get frames from {self.name} (frames={frames!r}): its render_mode is "
                f"{render_mode!r} (frames come from render() only with render_mode 'rgb_array') and "
                f"its observation space {obs_space} is not an image (a uint8 Box of shape (H, W, 3), "
                "(H, W, 1) or (H, W), or a Dict with one such 'image' or 'pixels' entry); make the "
                'env with render_mode="rgb_array"'
            )
        self._source, self._obs_key = source, key
        try:
            obs, info = env.reset()
        except Exception as e:
            raise RuntimeError(f"the first reset of {self.name} raised {type(e).__name__}: {e}") from e
        try:
            first = to_rgb(self._raw_frame(obs))
        except Exception as e:
            raise ValueError(f"the first frame of {self.name} cannot be served: {e}") from e
        self.height, self.width = int(first.shape[0]), int(first.shape[1])
        try:
            P.check_frame_size(self.width, self.height)
        except P.ProtocolError as e:
            raise ValueError(f"the frames of {self.name} cannot be served: {e}") from None
        if self._encoding == "rgb8" and self.width * self.height * 3 + 512 > P.MAX_MESSAGE_BYTES:
            raise ValueError(
                f"a {self.width}x{self.height} rgb8 frame does not fit a {P.MAX_MESSAGE_BYTES}-byte "
                "message; use encoding='png'"
            )
        lives = info.get("lives") if isinstance(info, dict) else None
        self.lives = isinstance(lives, numbers.Integral) and not isinstance(lives, (bool, np.bool_))
        spec_steps = getattr(spec, "max_episode_steps", None) if spec is not None else None
        self.welcome_env: Dict[str, Any] = {
            "name": self.name,
            "action_space": self.actions.welcome(),
            "width": self.width,
            "height": self.height,
            "encoding": self._encoding,
            "fps": self._fps,
            "lives": self.lives,
            "objects": objects,
            "max_episode_steps": int(spec_steps) if _is_int(spec_steps) else None,
        }
        self.server_name = f"octorm_env {__version__} (gymnasium {gymnasium.__version__})"
        # Refused here rather than at the first connection if it cannot be written.
        try:
            P.encode(P.WELCOME, self._welcome())
        except P.ProtocolError as e:
            raise ValueError(f"the Welcome for {self.name} cannot be sent: {e}") from None

    def _welcome(self) -> Dict[str, Any]:
        return {"protocol": P.PROTOCOL, "version": P.VERSION, "server": self.server_name, "env": self.welcome_env}

    def _listen(self, host: str, port: int) -> socket.socket:
        bind_host = "127.0.0.1" if host.lower() == "localhost" else host
        family = socket.AF_INET6 if ":" in bind_host else socket.AF_INET
        sock = socket.create_server((bind_host, port), family=family, backlog=8)
        sock.settimeout(0.25)  # so stop() is noticed between accepts
        return sock

    @property
    def address(self) -> Tuple[str, int]:
        """The actual ``(host, port)`` listened on (the port chosen when 0 was asked)."""
        host, port = self._listener.getsockname()[:2]
        return host, port

    @property
    def address_text(self) -> str:
        host, port = self.address
        return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    # -- serving -------------------------------------------------------------------------

    def serve_forever(self) -> None:
        """Answers connections one at a time until :meth:`stop`, ``max_connections`` or a
        KeyboardInterrupt; then closes the socket (and the environment, if it made it)."""
        served = 0
        try:
            while not self._stop.is_set():
                if self._max_connections is not None and served >= self._max_connections:
                    break
                try:
                    conn, peer = self._listener.accept()
                except socket.timeout:
                    continue
                except OSError as e:
                    if self._stop.is_set():
                        break
                    self._log(f"accept failed: {e}")
                    time.sleep(0.05)
                    continue
                served += 1
                self._serve_connection(conn, peer)
        finally:
            self.close()

    def stop(self) -> None:
        """Asks :meth:`serve_forever` (in another thread) to finish; the current connection,
        if any, is shut so its read returns at once."""
        self._stop.set()
        try:
            # Wakes a blocked accept() at once (Linux); elsewhere the accept timeout does.
            self._listener.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        with self._conn_lock:
            if self._conn is not None:
                try:
                    self._conn.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        try:
            self._listener.close()
        except OSError:
            pass
        self._close_env()

    def _close_env(self) -> None:
        if self._owns_env and getattr(self, "env", None) is not None:
            env, self.env = self.env, None  # type: ignore[assignment]
            try:
                env.close()
            except Exception as e:
                self._log(f"closing the environment raised {type(e).__name__}: {e}")

    def _serve_connection(self, conn: socket.socket, peer: Any) -> None:
        who = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) and len(peer) >= 2 else str(peer)
        with self._conn_lock:
            self._conn = conn
        try:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass
        session = _Session(self, conn, who)
        try:
            outcome = session.run()
            self._log(f"{session.label}: {outcome}")
        except _Refusal as r:
            self._log(f"{session.label}: refused ({r.code}): {r.message}")
            session.send_error(r.code, r.message)
        except _EnvFailure as e:
            self._log(f"{session.label}: env_error: {e}")
            session.send_error("env_error", str(e))
        except P.ConnectionClosed:
            if self._stop.is_set():
                self._log(f"{session.label}: closed, the server is stopping")
            else:
                self._log(f"{session.label}: closed by the trainer without a Bye")
        except P.ReadTimeout:
            limit = session.current_limit
            self._log(f"{session.label}: no message for {limit:g} s, closing")
            session.send_bye(f"no message for {limit:g} s (the server's idle timeout)")
        except P.ProtocolError as e:
            text = f"unreadable Hello: {e}" if not session.greeted else str(e)
            self._log(f"{session.label}: refused (bad_request): {text}")
            session.send_error("bad_request", text)
        except (OSError, socket.timeout) as e:
            if self._stop.is_set():
                self._log(f"{session.label}: closed, the server is stopping")
            else:
                self._log(f"{session.label}: connection lost: {e}")
        except KeyboardInterrupt:
            session.send_bye("the server is stopping")
            raise
        except Exception as e:  # a bug here must cost one connection, not the server
            self._log(f"{session.label}: internal error: {type(e).__name__}: {e}")
            session.send_error("internal", f"the server failed: {type(e).__name__}: {e}")
        finally:
            with self._conn_lock:
                self._conn = None
            try:
                conn.close()
            except OSError:
                pass

    # -- environment calls ---------------------------------------------------------------

    def _raw_frame(self, obs: Any) -> Any:
        if self._source == "render":
            return self.env.render()
        if self._obs_key is not None:
            if not isinstance(obs, dict) or self._obs_key not in obs:
                raise ValueError(f"the observation has no {self._obs_key!r} entry")
            return obs[self._obs_key]
        return obs

    def frame(self, obs: Any) -> np.ndarray:
        try:
            img = to_rgb(self._raw_frame(obs))
        except Exception as e:
            where = "render()" if self._source == "render" else "the observation"
            raise _EnvFailure(f"the frame from {where} cannot be sent: {type(e).__name__}: {e}") from None
        if img.shape[:2] != (self.height, self.width):
            raise _EnvFailure(
                f"the frame is {img.shape[1]}x{img.shape[0]}, but the Welcome declared "
                f"{self.width}x{self.height}"
            )
        return img

    def lives_of(self, info: Any) -> Optional[int]:
        if not self.lives:
            return None
        value = info.get("lives") if isinstance(info, dict) else None
        if not isinstance(value, numbers.Integral) or isinstance(value, (bool, np.bool_)) or value < 0:
            raise _EnvFailure(
                f"info['lives'] is {value!r}, but the Welcome declared lives: every observation needs "
                "an integer >= 0"
            )
        return int(value)

    def pace(self) -> None:
        """Sends no sooner than 1/fps after the previous Observation (a slower trainer is
        answered at once)."""
        if self._fps is None:
            return
        wait = self._last_sent + 1.0 / self._fps - time.monotonic()
        if wait > 0:
            time.sleep(wait)

    def encode_frame(self, img: np.ndarray) -> bytes:
        return img.tobytes() if self._encoding == "rgb8" else P.encode_png(img)


_F32_MAX = float(np.finfo(np.float32).max)


def _reward(value: Any) -> float:
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise _EnvFailure(f"the reward {value!r} (a {type(value).__name__}) is not a number")
    reward = float(value)
    if not math.isfinite(reward):
        raise _EnvFailure(f"the reward is {reward}, not a finite number")
    if abs(reward) > _F32_MAX:
        # The trainer stores rewards as 32-bit floats and refuses one that would overflow.
        raise _EnvFailure(f"the reward {reward} does not fit a 32-bit float")
    return reward


def _flag(name: str, value: Any) -> bool:
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value[()]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, numbers.Integral) and value in (0, 1):
        return bool(value)
    raise _EnvFailure(f"`{name}` is {value!r} (a {type(value).__name__}), not a boolean")


class _Session:
    """One connection: the handshake, then Reset/Step until it ends. Raises what ends it
    (a ``_Refusal``, ``_EnvFailure``, ``ProtocolError`` or ``OSError``); returns a line for
    the log when the trainer ends it cleanly."""

    def __init__(self, server: GameServer, conn: socket.socket, who: str) -> None:
        self.server = server
        self.conn = conn
        self.who = who
        self.label = f"connection from {who}"
        self.greeted = False
        self.frame_index = 0
        self.in_episode = False
        self.current_limit = 0.0

    # -- i/o ------------------------------------------------------------------------------

    def _read(self, limit: Optional[float]) -> P.Message:
        """The next message that is not a Heartbeat. Heartbeats do not extend the deadline:
        a trainer that only sends them is still idle."""
        self.current_limit = limit or 0.0
        deadline = None if limit is None else time.monotonic() + limit
        if deadline is None:
            self.conn.settimeout(None)
        while True:
            msg = P.read_message(self.conn, deadline=deadline)
            if msg.tag != P.HEARTBEAT:
                return msg

    def _send(self, tag: int, header: Dict[str, Any], blob: bytes = b"") -> None:
        # A trainer that stops reading must not block the server forever in sendall.
        self.conn.settimeout(self.server._idle_timeout)
        P.write_message(self.conn, tag, header, blob)

    def send_error(self, code: str, message: str) -> None:
        """Best effort: the Error, then a half-close, then a short drain, so the peer gets to
        read the reason before the socket goes."""
        try:
            self.conn.settimeout(2.0)
            P.write_message(self.conn, P.ERROR, {"code": code, "message": message})
            self.conn.shutdown(socket.SHUT_WR)
            end = time.monotonic() + _DRAIN_SECONDS
            drained = 0
            while drained < _DRAIN_BYTES:
                left = end - time.monotonic()
                if left <= 0:
                    break
                self.conn.settimeout(left)
                chunk = self.conn.recv(65536)
                if not chunk:
                    break
                drained += len(chunk)
        except (OSError, P.ProtocolError):
            pass

    def send_bye(self, reason: str) -> None:
        try:
            self.conn.settimeout(1.0)
            P.write_message(self.conn, P.BYE, {"reason": reason})
        except (OSError, P.ProtocolError):
            pass

    # -- the conversation -----------------------------------------------------------------

    def run(self) -> str:
        server = self.server
        msg = self._read(server._handshake_timeout)
        if msg.tag == P.BYE:
            return "closed before its Hello"
        if msg.tag != P.HELLO:
            raise _Refusal("bad_request", f"expected Hello, got {msg.kind}")
        self._check_hello(msg.header)
        self.greeted = True
        self._send(P.WELCOME, server._welcome())
        server._log(f"{self.label}: connected")
        while True:
            msg = self._read(server._idle_timeout)
            if msg.tag == P.RESET:
                self._reset(msg.header)
            elif msg.tag == P.STEP:
                self._step(msg.header)
            elif msg.tag == P.BYE:
                reason = msg.header.get("reason")
                return f"closed with Bye ({reason})" if isinstance(reason, str) and reason else "closed with Bye"
            elif msg.tag == P.ERROR:
                code, text = msg.header.get("code"), msg.header.get("message")
                return f"the trainer reported an error ({_show(code)}): {_show(text, 300)}"
            else:
                raise _Refusal(
                    "bad_request",
                    f"unexpected {msg.kind} message (a trainer sends Reset, Step, Heartbeat or Bye after the Welcome)",
                )

    def _check_hello(self, h: Dict[str, Any]) -> None:
        client = h.get("client", "an unnamed client")
        if not isinstance(client, str):
            raise _Refusal("bad_request", f"malformed Hello header: `client` must be a string, got {_show(client)}")
        self.label = f"`{client[:100]}` from {self.who}"
        protocol = h.get("protocol")
        if protocol != P.PROTOCOL:
            if "protocol" not in h:
                why = (
                    f"a Hollow Knight trainer connected (`{client[:100]}` sent a Hello without a \"protocol\" "
                    'field; Hollow Knight training connects to `octorm hk-bridge`)'
                )
            else:
                why = f"`{client[:100]}` asked for protocol {_show(protocol)}"
            raise _Refusal(
                "version_mismatch", f'this server speaks the octorm game protocol (protocol "game"); {why}'
            )
        if "version" not in h:
            raise _Refusal("bad_request", "malformed Hello header: missing field `version`")
        version = h.get("version")
        if not _is_int(version):
            raise _Refusal("bad_request", f"malformed Hello header: `version` must be an integer, got {_show(version)}")
        if version != P.VERSION:
            raise _Refusal(
                "version_mismatch",
                f"`{client[:100]}` speaks game protocol version {version}, this server speaks version {P.VERSION}",
            )
        token = h.get("token", "")
        if not isinstance(token, str):
            raise _Refusal("bad_request", f"malformed Hello header: `token` must be a string, got {_show(token)}")
        expected = self.server._token
        # surrogatepass: a JSON string may hold a lone surrogate, which must not be an error.
        given = token.encode("utf-8", "surrogatepass")
        if expected is not None and not hmac.compare_digest(expected.encode("utf-8", "surrogatepass"), given):
            raise _Refusal("bad_token", f"the token from `{client[:100]}` does not match this server's token")

    def _reset(self, h: Dict[str, Any]) -> None:
        seed = h.get("seed")
        if seed is not None and (not _is_int(seed) or not 0 <= seed < 2**64):
            raise _Refusal(
                "bad_request",
                f"invalid Reset: `seed` must be null or an integer in 0..2^64, got {_show(seed)}",
            )
        server = self.server
        self.in_episode = False
        try:
            obs, info = server.env.reset(seed=seed)
        except Exception as e:
            raise _EnvFailure(f"the environment's reset raised {type(e).__name__}: {e}") from None
        img = server.frame(obs)
        lives = server.lives_of(info)
        self._observe(img, 0.0, False, False, lives)
        self.in_episode = True

    def _step(self, h: Dict[str, Any]) -> None:
        if not self.in_episode:
            if self.frame_index == 0:
                raise _Refusal("not_ready", "Step before the first Reset of this connection; send a Reset first")
            raise _Refusal("not_ready", "Step after the episode ended (terminated or truncated); send a Reset first")
        if "action" not in h:
            raise _Refusal("bad_request", f"malformed Step header: missing field `action` ({self.server.actions.expected()})")
        server = self.server
        action = server.actions.parse(h["action"])
        try:
            result = server.env.step(action)
        except Exception as e:
            self.in_episode = False
            raise _EnvFailure(f"the environment's step raised {type(e).__name__}: {e}") from None
        if not isinstance(result, tuple) or len(result) != 5:
            raise _EnvFailure(
                "the environment's step returned something other than "
                "(observation, reward, terminated, truncated, info)"
            )
        obs, reward, terminated, truncated, info = result
        reward = _reward(reward)
        terminated = _flag("terminated", terminated)
        truncated = _flag("truncated", truncated)
        img = server.frame(obs)
        lives = server.lives_of(info)
        self._observe(img, reward, terminated, truncated, lives)
        self.in_episode = not (terminated or truncated)

    def _observe(self, img: np.ndarray, reward: float, terminated: bool, truncated: bool, lives: Optional[int]) -> None:
        server = self.server
        header: Dict[str, Any] = {
            "frame_index": self.frame_index,
            "width": server.width,
            "height": server.height,
            "encoding": server._encoding,
            "reward": reward,
            "terminated": terminated,
            "truncated": truncated,
        }
        if lives is not None:
            header["lives"] = lives
        try:
            blob = server.encode_frame(img)
            frame = P.encode(P.OBSERVATION, header, blob)
        except (P.ProtocolError, ValueError) as e:
            raise _EnvFailure(f"the frame cannot be sent: {e}") from None
        server.pace()
        self.conn.settimeout(server._idle_timeout)
        self.conn.sendall(frame)
        server._last_sent = time.monotonic()
        self.frame_index += 1


def serve(
    make_env: EnvFactory,
    address: str = DEFAULT_ADDRESS,
    token: Optional[str] = None,
    *,
    frames: str = "auto",
    encoding: str = "rgb8",
    fps: Optional[float] = None,
    idle_timeout: Optional[float] = 300.0,
    max_connections: Optional[int] = None,
    log: Optional[LogFn] = None,
    ready: Optional[Callable[[str, int], None]] = None,
    objects: Sequence[str] = (),
    handshake_timeout: Optional[float] = DEFAULT_HANDSHAKE_TIMEOUT,
) -> None:
    """Serves ``make_env``'s environment to octorm trainers until stopped.

    - ``make_env``: a zero-argument callable returning a ``gymnasium.Env``, or an Env. It is
      built once and kept across connections (a game may be slow to start, and a trainer that
      reconnects continues with the same game).
    - ``address``: ``HOST:PORT``; port 0 picks a free one. Off loopback a ``token`` is required:
      the connection is not encrypted, and the token keeps strangers from driving the game.
    - ``frames``: ``"auto"`` (``render()`` when ``render_mode == "rgb_array"``, else an image
      observation), ``"render"`` or ``"observation"``.
    - ``encoding``: ``"rgb8"`` (raw, for loopback) or ``"png"`` (smaller, for a network).
    - ``fps``: pace Observations to this many a second (a real-time game); ``None``: unpaced.
    - ``idle_timeout``: seconds without a message before a connection is closed.
    - ``max_connections``: stop after this many connections (for tests and one-shot runs).
    - ``log``: where one-line connection events go (default: stderr).
    - ``ready``: called with ``(host, port)`` once listening, for callers that need the port.
    - ``objects``: the game's object names, for the Welcome.
    - ``handshake_timeout``: the longest a new connection may take to send its Hello.

    Once listening it prints ``octorm_env: listening on HOST:PORT`` to stdout (flushed), so a
    process reading the server's output can learn the port. KeyboardInterrupt and SIGTERM
    close the socket and the environment; the KeyboardInterrupt is re-raised.
    """
    server = GameServer(
        make_env,
        address,
        token,
        frames=frames,
        encoding=encoding,
        fps=fps,
        idle_timeout=idle_timeout,
        max_connections=max_connections,
        log=log,
        objects=objects,
        handshake_timeout=handshake_timeout,
    )
    previous = None
    in_main = threading.current_thread() is threading.main_thread()
    try:
        if in_main and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            previous = signal.signal(signal.SIGTERM, _sigterm)
        print(f"octorm_env: listening on {server.address_text}", flush=True)
        if ready is not None:
            ready(*server.address)
        server.serve_forever()
    finally:
        server.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _sigterm(signum: int, frame: Any) -> None:
    # SIGTERM takes the same clean path as Ctrl-C: close the connection and the socket.
    raise KeyboardInterrupt("SIGTERM")


__all__ = ["serve", "GameServer", "ActionSpec", "describe_action_space", "parse_address", "is_loopback", "to_rgb"]
