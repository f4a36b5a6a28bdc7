"""Shared fixtures: a server on 127.0.0.1 port 0 in a thread, stopped (and checked to have
stopped) after each test."""

from __future__ import annotations

import os
import sys
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator, List

import pytest

# The tests exercise the working tree, installed or not.
PYTHON_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if PYTHON_DIR not in sys.path:
    sys.path.insert(0, PYTHON_DIR)

from octorm_env.server import GameServer  # noqa: E402


@dataclass
class Running:
    server: GameServer
    port: int
    logs: List[str]

    @property
    def address(self) -> tuple:
        return ("127.0.0.1", self.port)


@contextmanager
def running(make_env: Any, **kwargs: Any) -> Iterator[Running]:
    logs: List[str] = []
    kwargs.setdefault("log", logs.append)
    kwargs.setdefault("idle_timeout", 10.0)
    address = kwargs.pop("address", "127.0.0.1:0")
    server = GameServer(make_env, address, **kwargs)
    thread = threading.Thread(target=server.serve_forever, name="octorm_env-test-server", daemon=True)
    thread.start()
    try:
        yield Running(server, server.address[1], logs)
    finally:
        server.stop()
        thread.join(10)
        assert not thread.is_alive(), "the server thread did not stop"


@pytest.fixture
def serve_env():
    return running
