"""``python -m octorm_env``: the listening line, exit codes and one-line errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from conftest import PYTHON_DIR

from octorm_env import protocol as P
from octorm_env.client import GameClient


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = PYTHON_DIR + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "octorm_env", *args], capture_output=True, text=True, timeout=timeout, env=_env()
    )


def _start(*args: str) -> tuple:
    proc = subprocess.Popen(
        [sys.executable, "-m", "octorm_env", "serve", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    line = proc.stdout.readline()
    assert line.startswith("octorm_env: listening on 127.0.0.1:"), (line, proc.stderr.read() if proc.poll() is not None else "")
    port = int(line.rsplit(":", 1)[1])
    return proc, port


def test_help_documents_every_option():
    out = _run("serve", "--help").stdout
    for option in (
        "ENV_ID", "--kwargs", "--address", "--token", "--token-file", "--encoding", "--frames",
        "--fps", "--idle-timeout", "--max-connections", "module:callable",
    ):
        assert option in out, option
    assert "serve" in _run("--help").stdout


def test_serve_catch_then_stop_after_max_connections(tmp_path):
    token = tmp_path / "token"
    token.write_text("tok\n")
    proc, port = _start(
        "octorm_env/Catch-v0", "--address", "127.0.0.1:0", "--max-connections", "1",
        "--kwargs", '{"keys": true}', "--token-file", str(token), "--encoding", "png",
    )
    try:
        with GameClient(("127.0.0.1", port), token="tok") as c:
            assert c.env["action_space"]["type"] == "multi_binary"
            assert c.env["encoding"] == "png"
            assert c.reset(seed=1).frame.shape == (128, 128, 3)
            c.step([1, 0])
            c.bye()
        assert proc.wait(20) == 0
        assert "closed with Bye" in proc.stderr.read()
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_module_callable_and_sigterm():
    proc, port = _start("octorm_env.examples.catch:CatchEnv", "--address", "127.0.0.1:0", "--kwargs", '{"size": 64}')
    try:
        with GameClient(("127.0.0.1", port)) as c:
            assert (c.env["width"], c.env["height"], c.env["name"]) == (64, 64, "CatchEnv")
            c.reset()
            time.sleep(0.1)
            # SIGTERM mid-session: the trainer is told, the server exits cleanly.
            proc.send_signal(signal.SIGTERM)
            msg = c.recv()
            assert msg.tag == P.BYE and msg.header["reason"] == "the server is stopping"
        assert proc.wait(20) == 0
        assert "stopped" in proc.stderr.read()
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()


@pytest.mark.parametrize(
    "args, text",
    [
        (["octorm_env/Catch-v0", "--kwargs", "{nope"], "--kwargs is not valid JSON"),
        (["octorm_env/Catch-v0", "--kwargs", "[1]"], "--kwargs must be a JSON object"),
        (["NoSuchGame-v0"], "unknown environment id 'NoSuchGame-v0'"),
        (["octorm_env/Catch-v0", "--address", "0.0.0.0:0"], "a token is required to listen off loopback"),
        (["octorm_env/Catch-v0", "--address", "nowhere"], "address must be HOST:PORT"),
        (["octorm_env/Catch-v0", "--kwargs", '{"bogus": 1}'], "TypeError"),
        (["octorm_env/Catch-v0", "--token-file", "/nonexistent/token"], "cannot read --token-file"),
        (["no_such_module_xyz:make"], "cannot import 'no_such_module_xyz'"),
        (["gymnasium.spaces:Discrete", "--kwargs", '{"n": 2}'], "not a gymnasium.Env"),
        (["octorm_env/Catch-v0", "--fps", "-1"], "fps must be a positive number"),
    ],
)
def test_setup_errors_are_one_line_and_exit_2(args, text):
    r = _run("serve", *args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("octorm_env: error: ") and text in lines[0], r.stderr
