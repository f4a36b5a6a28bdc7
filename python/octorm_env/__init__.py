"""Serve a Gymnasium environment to octorm over the game protocol (``docs/game-protocol.md``).

``python -m octorm_env serve ENV_ID`` from a shell, or :func:`serve` from Python. Importing
the package registers ``octorm_env/Catch-v0``, the port of octorm's toy game, so the Rust
and the Python sides can be checked against the same game.
"""

from __future__ import annotations

__version__ = "0.1.0"

import gymnasium as _gymnasium

from .protocol import ProtocolError
from .server import GameServer, serve

CATCH_ID = "octorm_env/Catch-v0"


def _register() -> None:
    # Guarded so that importing twice (or a reload) does not warn about re-registration.
    if CATCH_ID not in _gymnasium.registry:
        _gymnasium.register(id=CATCH_ID, entry_point="octorm_env.examples.catch:CatchEnv")


_register()

__all__ = ["__version__", "serve", "GameServer", "ProtocolError", "CATCH_ID"]
