"""``python -m octorm_env serve ENV_ID``: serve a Gymnasium environment to octorm.

Every setup problem (bad ``--kwargs``, an unknown id, an unsupported action space, a port in
use) is one line on stderr and exit code 2, so a script or a supervisor can tell a bad
command from a server that ran and stopped (exit 0).
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import re
import sys
from typing import Any, Callable, Dict, List, NoReturn, Optional

from . import __version__

_CALLABLE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")


class _SetupError(Exception):
    pass


def _fail(message: str) -> NoReturn:
    print(f"octorm_env: error: {' '.join(str(message).split())}", file=sys.stderr, flush=True)
    raise SystemExit(2)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m octorm_env",
        description="Serve a Gymnasium environment to an octorm trainer over the octorm game "
        "protocol (docs/game-protocol.md). The trainer connects with env.kind = \"remote\".",
    )
    parser.add_argument("--version", action="version", version=f"octorm_env {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    s = sub.add_parser(
        "serve",
        help="serve one environment until interrupted",
        description="Make the environment once and serve it to one trainer at a time. Prints "
        "'octorm_env: listening on HOST:PORT' on stdout when ready; logs connections on stderr.",
    )
    s.add_argument(
        "env_id",
        metavar="ENV_ID",
        help="a Gymnasium id (ALE/Pong-v5, MiniGrid-Empty-5x5-v0, octorm_env/Catch-v0), made with "
        "gymnasium.make(ENV_ID, render_mode=\"rgb_array\", **KWARGS); or module:callable, a "
        "function or class returning a gymnasium.Env, called with KWARGS (and "
        "render_mode=\"rgb_array\" where it takes one)",
    )
    s.add_argument("--kwargs", default="{}", metavar="JSON", help="keyword arguments for the environment, a JSON object (default {}); a render_mode here replaces rgb_array")
    s.add_argument("--address", default="127.0.0.1:7800", metavar="HOST:PORT", help="where to listen (default 127.0.0.1:7800; port 0 picks a free one; [::1]:PORT for IPv6). Off loopback a token is required")
    tok = s.add_mutually_exclusive_group()
    tok.add_argument("--token", metavar="T", help="the shared secret the trainer must send (env.token); visible to other users in the process list, so prefer --token-file")
    tok.add_argument("--token-file", metavar="F", help="a file holding the shared secret (surrounding whitespace is ignored)")
    s.add_argument("--encoding", choices=("rgb8", "png"), default="rgb8", help="how frames are sent: rgb8 raw bytes (default; best on loopback) or png (smaller, for a network)")
    s.add_argument("--frames", choices=("auto", "render", "observation"), default="auto", help="where frames come from: render() (needs render_mode rgb_array), an image observation, or auto (render when it can; default)")
    s.add_argument("--fps", type=float, metavar="F", help="pace Observations to F a second (a real-time game); default unpaced")
    s.add_argument("--idle-timeout", type=float, default=300.0, metavar="S", help="close a connection that sends no message for S seconds (default 300)")
    s.add_argument("--max-connections", type=int, metavar="N", help="stop after N connections (default: serve until interrupted)")
    s.add_argument("--objects", default="", metavar="NAMES", help="comma-separated object names to announce in the Welcome (default none)")
    return parser


def _import_registries() -> None:
    """ale-py and MiniGrid register their ids only when imported; both are optional."""
    import gymnasium

    for name in ("ale_py", "minigrid"):
        try:
            module = importlib.import_module(name)
        except ImportError:
            continue
        except Exception as e:  # installed but broken: say so, and serve what still can be
            print(f"octorm_env: note: {name} is installed but failed to import ({type(e).__name__}: {e})", file=sys.stderr)
            continue
        register = getattr(gymnasium, "register_envs", None)
        if name == "ale_py" and callable(register):
            register(module)


def _accepts(fn: Callable[..., Any], name: str) -> bool:
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == name or p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


def make_env(env_id: str, kwargs: Dict[str, Any]) -> Any:
    """The environment for ``ENV_ID``; any failure is a ``_SetupError`` with one line."""
    import gymnasium

    kwargs = dict(kwargs)
    if _CALLABLE.match(env_id):
        module_name, _, attr = env_id.partition(":")
        try:
            obj: Any = importlib.import_module(module_name)
        except ImportError as e:
            raise _SetupError(f"cannot import {module_name!r} for {env_id!r}: {e}") from None
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise _SetupError(f"{module_name!r} has no {attr!r} (from {env_id!r})")
            obj = getattr(obj, part)
        if not callable(obj):
            raise _SetupError(f"{env_id!r} is not callable")
        if "render_mode" not in kwargs and _accepts(obj, "render_mode"):
            kwargs["render_mode"] = "rgb_array"
        try:
            env = obj(**kwargs)
        except Exception as e:
            raise _SetupError(f"{env_id}(**{json.dumps(kwargs)}) raised {type(e).__name__}: {e}") from None
        if not isinstance(env, gymnasium.Env):
            raise _SetupError(f"{env_id!r} returned a {type(env).__name__}, not a gymnasium.Env")
        return env
    kwargs.setdefault("render_mode", "rgb_array")
    try:
        return gymnasium.make(env_id, **kwargs)
    except gymnasium.error.UnregisteredEnv as e:
        raise _SetupError(
            f"unknown environment id {env_id!r}: {e} (gymnasium.pprint_registry() lists the "
            "registered ids; ALE ids need ale-py and MiniGrid ids minigrid installed; a "
            "module:callable names a factory)"
        ) from None
    except Exception as e:
        raise _SetupError(f"gymnasium.make({env_id!r}, **{json.dumps(kwargs)}) raised {type(e).__name__}: {e}") from None


def _read_token(args: argparse.Namespace) -> Optional[str]:
    if args.token is not None:
        if not args.token:
            raise _SetupError("--token is empty; leave it out for no token")
        return args.token
    if args.token_file is None:
        return None
    try:
        with open(args.token_file, encoding="utf-8") as f:
            token = f.read().strip()
    except (OSError, UnicodeDecodeError) as e:
        raise _SetupError(f"cannot read --token-file {args.token_file!r}: {e}") from None
    if not token:
        raise _SetupError(f"--token-file {args.token_file!r} is empty")
    return token


def _serve(args: argparse.Namespace) -> int:
    try:
        kwargs = json.loads(args.kwargs)
    except ValueError as e:
        raise _SetupError(f"--kwargs is not valid JSON ({e}): {args.kwargs!r}") from None
    if not isinstance(kwargs, dict):
        raise _SetupError(f"--kwargs must be a JSON object like '{{\"size\": 5}}', got {args.kwargs!r}")
    token = _read_token(args)
    objects: List[str] = [o.strip() for o in args.objects.split(",") if o.strip()]
    from .server import is_loopback, parse_address, serve

    host, _ = parse_address(args.address)  # refused before the (maybe slow) env is made
    if token is None and not is_loopback(host):
        raise _SetupError(
            f"a token is required to listen off loopback (--address {args.address}): pass "
            "--token-file FILE (or --token T) and set the same env.token / env.token_file on the trainer"
        )
    _import_registries()
    env = make_env(args.env_id, kwargs)
    try:
        server_args = dict(
            frames=args.frames,
            encoding=args.encoding,
            fps=args.fps,
            idle_timeout=args.idle_timeout,
            max_connections=args.max_connections,
            objects=objects,
        )
        # The instance, not a factory: this function made it, so this function closes it.
        serve(env, args.address, token, **server_args)  # type: ignore[arg-type]
    except (ValueError, RuntimeError) as e:
        raise _SetupError(str(e)) from None
    except OSError as e:
        raise _SetupError(f"cannot listen on {args.address}: {e}") from None
    finally:
        try:
            env.close()
        except Exception:
            pass
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "serve":
            return _serve(args)
    except _SetupError as e:
        _fail(str(e))
    except ValueError as e:
        _fail(str(e))
    except KeyboardInterrupt:
        print("octorm_env: stopped", file=sys.stderr, flush=True)
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
