"""``python -m pimpcs.ui``: the MLflow UI on a pimpcs store, opened where a researcher starts.

MLflow 3.18's UI opens every experiment on its GenAI page (its own choice, a browser-stored
toggle that ignores the experiment's ``mlflow.experimentKind`` tag) and its runs table on
no metric column. This command serves the store with ``mlflow server`` (SQLite by default,
any tracking URI) and prints, per experiment, the link to its **runs table** in pimpcs's view
(``?workflowType=machine_learning&viewStateShareKey=pimpcs``: the headline metric columns,
sorted by the suite's success rate; see :mod:`pimpcs.tracking.run_record`); a tracking
server's URI (``http://...``) gets the links to its own UI. With
``--optuna-storage`` it also serves the tuning studies with optuna-dashboard. Ctrl-C stops
both. Written by hand because neither server prints such links; the serving is theirs.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from urllib.parse import urlsplit

from pimpcs.plugins.tuning.storage import ForeignStorage, check_study_storage, sqlite_path
from pimpcs.tracking.run_record import runs_view_url
from pimpcs.tracking.store import ForeignStore, check_store, resolve_uri


class BadArgument(ValueError):
    """Printed as one line; exit 2."""


def _port(key: str, value: int, host: str) -> int:
    if not 1 <= value <= 65535:
        raise BadArgument(f"{key}={value} is invalid: a port is 1..65535")
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the servers bind
        try:
            s.bind((host, value))
        except OSError as e:
            msg = f"{key}={value} is invalid: {host}:{value} is in use ({e.strerror})"
            raise BadArgument(msg) from None
    return value


def _wait(url: str, proc: subprocess.Popen, what: str, timeout: float = 120.0) -> None:
    """Until ``url`` answers (a server's start-up: seconds, minutes on a loaded machine)."""
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited {proc.returncode} before it answered at {url}")
        try:
            with urllib.request.urlopen(url, timeout=5):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what} did not answer at {url} in {timeout:.0f} s") from None
            time.sleep(0.5)


def _optuna_storage(url: str) -> None:
    """A study storage that exists and is Optuna's: optuna-dashboard would create a missing
    SQLite file and add its tables to another program's."""
    try:
        check_study_storage(url, "--optuna-storage")
        path = sqlite_path(url)
    except ForeignStorage as e:
        raise BadArgument(str(e)) from None
    if path is not None and (not path.exists() or path.stat().st_size == 0):
        raise BadArgument(
            f"--optuna-storage={url!r} is invalid: {path} holds no study (missing or empty); "
            "give the storage a tuning sweep wrote (e.g. sqlite:///optuna.db)"
        )


def experiment_links(uri: str, base: str) -> list[tuple[str, str]]:
    """``(experiment name, runs-view link)`` of every experiment of the store with runs."""
    # mlflow is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    import mlflow

    client = mlflow.MlflowClient(uri)
    out = []
    for e in client.search_experiments():
        if client.search_runs([e.experiment_id], max_results=1):
            out.append((e.name, runs_view_url(base, e.experiment_id)))
    return out


def server_env() -> dict[str, str]:
    """This process's environment for ``mlflow server``, with MLflow's server-side jobs (GenAI
    scorers, prompt optimisation: none of pimpcs's; a job runner and eight Huey consumers, each
    a Python importing MLflow, about 19 CPU-s of a start) off unless the environment sets
    ``MLFLOW_SERVER_ENABLE_JOB_EXECUTION``."""
    return {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", **os.environ}


def serve(
    procs: list[subprocess.Popen],
    uri: str,
    host: str,
    port: int,
    optuna: str | None,
    optuna_port: int,
    artifacts: str | None,
    workers: int = 1,
) -> list[str]:
    """Start ``mlflow server`` (and optuna-dashboard), appending each to ``procs`` as it starts
    (the caller stops them, whatever happens); returns the lines to print once both answer.
    ``workers``: the server's uvicorn worker processes (MLflow's own default is 4, each
    importing MLflow at start; one person's browser is served by one)."""
    bin_dir = Path(sys.executable).parent
    mlflow_bin = shutil.which("mlflow", path=str(bin_dir)) or "mlflow"
    cmd = [mlflow_bin, "server", "--backend-store-uri", uri, "--host", host, "--port", str(port)]
    cmd += ["--workers", str(workers)]
    if artifacts:
        cmd += ["--artifacts-destination", artifacts]
    base = f"http://{host}:{port}"
    lines = []
    start(procs, cmd, server_env())
    links = experiment_links(uri, base)  # read from the store while the server starts
    _wait(f"{base}/health", procs[0], "mlflow server")
    lines.append(f"MLflow UI on {uri}: {base}")
    lines += [f"  {name}: {link}" for name, link in links] or ["  (no runs yet)"]
    if optuna:
        dash = shutil.which("optuna-dashboard", path=str(bin_dir)) or "optuna-dashboard"
        start(procs, [dash, optuna, "--host", host, "--port", str(optuna_port)])
        url = f"http://{host}:{optuna_port}"
        _wait(f"{url}/api/studies", procs[1], "optuna-dashboard")
        lines.append(f"optuna-dashboard on {optuna}: {url}/dashboard")
    return lines


STOPPING = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Stopped(BaseException):
    """A stopping signal arrived (raised by the handlers :func:`main` installs first)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.code = 130 if signum == signal.SIGINT else 128 + signum


def _raise_stopped(signum, frame):
    raise Stopped(signum)


def start(procs: list[subprocess.Popen], cmd: list[str], env: dict | None = None) -> None:
    """Start ``cmd`` (in ``env``, default this process's environment) in a session of its own
    (its workers too) and append it to ``procs`` with the stopping signals blocked meanwhile:
    a signal arriving during the start is delivered once the server is in ``procs``, so the
    handler's unwinding always finds it to stop. The child unblocks them before it runs (it
    inherits the mask otherwise). Logs go to stderr."""

    def child() -> None:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOPPING)

    old = signal.pthread_sigmask(signal.SIG_BLOCK, STOPPING)
    try:
        procs.append(
            subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stdout=sys.stderr, start_new_session=True,
                preexec_fn=child, env=env,
            )
        )  # fmt: skip
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def stop(procs: list[subprocess.Popen]) -> None:
    """SIGTERM to each server's process group, SIGKILL to what is left after 30 s."""
    for p in procs:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pimpcs.ui", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--tracking-uri", default=None, help="default: sqlite:///./mlflow.db")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=5000)
    ap.add_argument("--artifacts", default=None, help="artifact root of a store without one")
    ap.add_argument("--optuna-storage", default=None, help="also serve these tuning studies")
    ap.add_argument("--optuna-port", type=int, default=8080)
    ap.add_argument("--workers", type=int, default=1,
                    help="the MLflow server's worker processes (default 1: one user)")  # fmt: skip
    a = ap.parse_args(argv)
    uri = resolve_uri(a.tracking_uri)
    scheme = uri.split("://", 1)[0]
    if scheme in ("http", "https"):  # a tracking server serves its own UI: the links only
        u = urlsplit(uri)
        try:  # first a plain connection: MLflow's client retries a closed port for minutes
            port = u.port or (443 if scheme == "https" else 80)
            socket.create_connection((u.hostname, port), timeout=5).close()
            links = experiment_links(uri, uri)
        except Exception as e:
            print(
                f"pimpcs.ui: --tracking-uri={uri!r}: the server did not answer ({e})",
                file=sys.stderr,
            )
            return 2
        print(f"MLflow UI of the tracking server {uri}")
        print("\n".join(f"  {name}: {link}" for name, link in links) or "  (no runs yet)")
        return 0
    try:
        if scheme not in ("sqlite", "postgresql", "postgresql+psycopg2", "mysql"):
            raise BadArgument(
                f"--tracking-uri={a.tracking_uri!r} is invalid: a database store "
                "(sqlite:///..., postgresql://..., mysql://...) or a tracking server (http://...)"
            )
        check_store(uri, "--tracking-uri", must_exist=True, value=a.tracking_uri or uri)
        _port("--port", a.port, a.host)
        if a.workers < 1:
            raise BadArgument(f"--workers={a.workers} is invalid: a whole number >= 1")
        if a.optuna_storage:
            _optuna_storage(a.optuna_storage)
            _port("--optuna-port", a.optuna_port, a.host)
        if a.artifacts is None and uri.startswith("sqlite:///"):
            a.artifacts = str(Path(uri[len("sqlite:///") :]).parent / "mlartifacts")
    except (BadArgument, ForeignStore) as e:
        print(f"pimpcs.ui: {e}", file=sys.stderr)
        return 2
    # the handlers before any server starts: a signal at any phase of the start-up unwinds
    # to the finally below, which stops every server started (start() adds each atomically)
    previous = {sig: signal.signal(sig, _raise_stopped) for sig in STOPPING}
    procs: list[subprocess.Popen] = []
    try:
        try:
            lines = serve(procs, uri, a.host, a.port, a.optuna_storage, a.optuna_port,
                          a.artifacts, a.workers)  # fmt: skip
        except RuntimeError as e:
            print(f"pimpcs.ui: {e}", file=sys.stderr)
            return 1
        print("\n".join(lines), flush=True)
        print("Ctrl-C stops the servers.", flush=True)
        while all(p.poll() is None for p in procs):
            time.sleep(0.5)
        return 1  # a server exited by itself
    except Stopped as e:
        print(f"pimpcs.ui: stopped by {signal.Signals(e.args[0]).name}", file=sys.stderr)
        return e.code
    finally:
        for sig in STOPPING:  # a second signal while stopping: still stop them
            signal.signal(sig, signal.SIG_IGN)
        stop(procs)
        for sig, h in previous.items():
            signal.signal(sig, h)
