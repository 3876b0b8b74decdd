"""``python -m pimpcs.ui`` stopped by a signal at each phase of its start-up: it exits with the
signal's code and leaves no server (nor a server's worker) behind, and the port is free again.

The phases are found from outside, as a user's Ctrl-C or a supervisor's SIGTERM would land:
the MLflow server process has just appeared; it answers on its port (the UI is still reading the
store for its links); the UI has printed its links and waits.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.servers import free_port


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                ppid = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid == pid:
                out.append(int(p.name))
    return out


def _group_commands(pgid: int) -> list[str]:
    """The command lines of the live processes of process group ``pgid``."""
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text()
            cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[2]) == pgid and fields[0] not in "ZX":
            out.append(cmd)
    return out


def _answers(port: int) -> bool:
    import urllib.request

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2):
            return True
    except OSError:
        return False


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    import mlflow

    d = tmp_path_factory.mktemp("ui-store")
    mlflow.MlflowClient(f"sqlite:///{d / 'mlflow.db'}").create_experiment("probe")
    return d / "mlflow.db"


PHASES = [
    ("server-started", signal.SIGTERM),
    ("server-answers", signal.SIGTERM),
    ("serving", signal.SIGINT),
]


@pytest.mark.parametrize("phase,sig", PHASES, ids=[p for p, _ in PHASES])
def test_a_signal_at_each_start_up_phase_stops_every_server(tmp_path, store, phase, sig):
    port = free_port()
    cmd = [sys.executable, "-m", "pimpcs.ui", "--tracking-uri", f"sqlite:///{store}"]
    ui = subprocess.Popen(
        [*cmd, "--port", str(port)],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    server = None
    try:
        deadline = time.monotonic() + 240
        while server is None and time.monotonic() < deadline and ui.poll() is None:
            kids = _children(ui.pid)
            server = kids[0] if kids else None
            time.sleep(0.02)
        assert server is not None, "the UI never started its MLflow server"
        pgid = os.getpgid(server)
        if phase == "server-answers":
            while not _answers(port) and time.monotonic() < deadline:
                time.sleep(0.05)
        elif phase == "serving":
            line = ""
            while "Ctrl-C stops" not in line and time.monotonic() < deadline:
                line = ui.stdout.readline()
            # serving runs: MLflow's uvicorn workers, not its server-side jobs' Huey consumers
            group = _group_commands(pgid)
            assert any("uvicorn" in c for c in group), group
            assert not any("huey" in c or "_job_runner" in c for c in group), group
        os.kill(ui.pid, sig)
        _, err = ui.communicate(timeout=90)
    finally:
        if ui.poll() is None:
            ui.kill()
    assert ui.returncode == (130 if sig == signal.SIGINT else 128 + sig), err[-2000:]
    assert "Traceback" not in err, err[-2000:]
    t_end = time.monotonic() + 10
    while _group_alive(pgid) and time.monotonic() < t_end:
        time.sleep(0.2)
    assert not _group_alive(pgid), f"the MLflow server's process group {pgid} outlived the UI"
    assert _port_free(port)
