"""The CLI at its edges with the outside: a router that does not answer, the daemons'
versions, and a run started with Ctrl-C ignored (a background job of a script)."""

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

import viscover

pytestmark = pytest.mark.integration  # starts processes and zenoh sessions


def _program(cmd):
    """(program, arguments): ``-m viscover`` as given; a daemon by its console script, as
    a user starts it."""
    if cmd[0] == "-m":
        return [sys.executable, "-m", cmd[1]], cmd[2:]
    return [str(Path(sys.executable).parent / cmd[0])], cmd[1:]


def _dead_endpoint() -> str:
    with socket.socket() as s:  # a free port that nobody listens on once closed
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.mark.parametrize("cmd", [
    ["-m", "viscover", "run", "scene_b", "--steps", "3", "--connect", "EP"],
    ["agentd", "--id", "0", "--scenario", "scene_b", "--run", "x",
     "--insecure", "--connect", "EP"],
    ["worldsim", "--scenario", "scene_b", "--run", "x", "--insecure",
     "--connect", "EP"],
])
def test_a_router_that_does_not_answer_is_one_line_naming_connect(cmd, tmp_path):
    ep = _dead_endpoint()
    prog, args = _program(cmd)
    p = subprocess.run(prog + [ep if a == "EP" else a for a in args], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--connect {ep}" in lines[0], p.stderr
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("program", ["viscover", "agentd", "worldsim"])
def test_every_program_prints_the_version(program):
    p = subprocess.run([str(Path(sys.executable).parent / program), "--version"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0
    assert p.stdout.split() == [program, viscover.__version__]


def test_a_run_that_starts_with_ctrl_c_ignored_keeps_ignoring_it(tmp_path):
    """A shell script's background job starts with SIGINT ignored; the launcher's own
    handling of Ctrl-C while children start must not turn it back on for a moment."""
    proc = subprocess.Popen([sys.executable, "-m", "viscover", "run", "scene_a_convex",
                             "--steps", "60", "--quiet"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:  # through the start-up
        proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "interrupted" not in err
