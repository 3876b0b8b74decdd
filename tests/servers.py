"""Real servers on 127.0.0.1 for the scale-out tests, started and stopped here.

PostgreSQL from its own binaries (``initdb`` / ``pg_ctl`` in a temporary directory, trust
authentication on loopback; as root the server runs as the ``postgres`` user, since PostgreSQL
refuses root), an ``mlflow server`` on PostgreSQL with served artifacts, and a Ray head node
(``ray start --head``, 2 CPUs, token authentication with a token of its own, stopped by
killing the processes of its temp dir). Missing binaries fail the test (CI installs them: they
are not optional here).
"""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from pimpcs.cli.ui import server_env

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pg_bin(name: str) -> str:
    found = shutil.which(name) or next(
        iter(sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))), None
    )
    if not found:
        pytest.fail(f"PostgreSQL's {name} not found: scripts/setup.sh installs Debian's postgresql")
    return found


@dataclass
class Postgres:
    port: int
    user: str = "postgres"

    def url(self, db: str) -> str:
        return f"postgresql://{self.user}@127.0.0.1:{self.port}/{db}"

    def createdb(self, db: str) -> str:
        subprocess.run(
            [_pg_bin("createdb"), "-h", "127.0.0.1", "-p", str(self.port), "-U", self.user, db],
            check=True,
        )
        return self.url(db)


@contextlib.contextmanager
def postgres_server() -> Iterator[Postgres]:
    as_root = os.geteuid() == 0
    run_as = ["runuser", "-u", "postgres", "--"] if as_root else []
    d = Path(tempfile.mkdtemp(prefix="pimpcs-pg-"))  # /tmp: the postgres user can reach it
    if as_root:
        shutil.chown(d, "postgres")
    data, port = d / "data", free_port()
    subprocess.run(
        [*run_as, _pg_bin("initdb"), "-D", str(data), "-U", "postgres", "-A", "trust",
         "-E", "UTF8", "--no-sync"],
        check=True, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    opts = f"-p {port} -k {d} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=200"
    ctl = [*run_as, _pg_bin("pg_ctl"), "-D", str(data), "-l", str(d / "log"), "-w"]
    try:  # a failed start is stopped and removed too
        subprocess.run([*ctl, "-o", opts, "start"], check=True, stdout=subprocess.DEVNULL)
        yield Postgres(port)
    finally:
        subprocess.run([*ctl, "-m", "fast", "stop"], stdout=subprocess.DEVNULL)
        shutil.rmtree(d, ignore_errors=True)


def _wait_http(url: str, proc: subprocess.Popen, timeout: float, log: Path) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            pytest.fail(f"{url}: server exited {proc.returncode}:\n{log.read_text()[-3000:]}")
        with contextlib.suppress(OSError), urllib.request.urlopen(url, timeout=2) as r:
            if r.status == 200:
                return
        time.sleep(0.5)
    pytest.fail(f"{url} did not answer in {timeout} s:\n{log.read_text()[-3000:]}")


@dataclass
class MlflowServer:
    uri: str
    backend: str
    artifacts: Path


@contextlib.contextmanager
def mlflow_server(backend: str, workdir: Path) -> Iterator[MlflowServer]:
    """``mlflow server`` on ``backend`` serving artifacts from ``workdir/artifacts``."""
    port, art = free_port(), workdir / "artifacts"
    art.mkdir(parents=True, exist_ok=True)
    log = workdir / "mlflow-server.log"
    cmd = [
        sys.executable, "-m", "mlflow", "server", "--backend-store-uri", backend,
        "--artifacts-destination", str(art), "--host", "127.0.0.1", "--port", str(port),
        "--workers", "1",
    ]  # fmt: skip
    with open(log, "w") as out:
        # as pimpcs.ui serves a store: without MLflow's server-side jobs
        proc = subprocess.Popen(
            cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True, env=server_env()
        )
    try:
        _wait_http(f"http://127.0.0.1:{port}/health", proc, 120, log)
        yield MlflowServer(f"http://127.0.0.1:{port}", backend, art)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, 15)
        proc.wait(timeout=30)


CLUSTER_DIRS: list[str] = []  # every Ray temp dir of this run, checked again at its end


@dataclass
class RayCluster:
    address: str
    temp_dir: Path
    token_path: Path  # this cluster's authentication token (RAY_AUTH_TOKEN_PATH)

    @property
    def env(self) -> dict[str, str]:
        """What a driver of this cluster needs in its environment."""
        return {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(self.token_path)}


@contextlib.contextmanager
def ray_cluster(num_cpus: int = 2) -> Iterator[RayCluster]:
    """A Ray head node on 127.0.0.1 with ``num_cpus`` CPUs and token authentication on, as a
    production cluster has it: a new token in the cluster's temp dir, given to the head (and so
    to its raylet and workers) through ``RAY_AUTH_TOKEN_PATH``; drivers take ``cluster.env``.
    Nothing is read from or written to ``~/.ray``, so a token left by earlier work cannot make
    the tests pass. Stopped by killing the processes of its temp dir at the end."""
    import secrets

    port = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))  # short: Ray's socket paths
    token = tmp / "auth_token"
    token.write_text(secrets.token_hex(32))  # what `ray get-auth-token --generate` writes
    token.chmod(0o600)
    cluster = RayCluster(f"127.0.0.1:{port}", tmp, token)
    CLUSTER_DIRS.append(str(tmp))
    # workers at the tests' own priority: Ray's default niceness 15 starves them behind the
    # other test worker's commands (pytest-xdist on 2 cores: a tiny Ray sweep took 3x longer)
    env = dict(
        os.environ, RAY_USAGE_STATS_ENABLED="0", PIMPCS_PROGRESS="0", RAY_worker_niceness="0",
        **cluster.env,
    )  # fmt: skip
    ray = [str(BIN / "ray")]
    cmd = [
        *ray, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
        f"--num-cpus={num_cpus}", "--include-dashboard=false", "--disable-usage-stats",
        f"--temp-dir={tmp}", "--object-store-memory=200000000",
    ]  # fmt: skip
    try:  # a failed or half-done start is cleaned up too
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
        if r.returncode != 0:
            pytest.fail(
                f"ray start failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
            )
        yield cluster
    finally:
        _stop_processes_naming(str(tmp))
        shutil.rmtree(tmp, ignore_errors=True)


def processes_marked(marker: str) -> list[int]:
    """The processes (not this one) whose command line or environment names ``marker``. The
    environment or the files it holds open name ``marker`` (:func:`_traits`)."""
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit() and int(p.name) != os.getpid():
            with contextlib.suppress(OSError):
                if (p / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                    continue  # a zombie has no process left to stop
                if any(marker in t for t in _traits(p)):
                    out.append(int(p.name))
    return out


def _traits(p: Path) -> Iterator[str]:
    """What a process shows of itself: its command line, its environment, its open files.
    Ray's agents overwrite both the command line and the environment with a title
    (setproctitle), but keep their logs under the cluster's temp dir open."""
    for part in ("cmdline", "environ"):
        with contextlib.suppress(OSError):
            yield (p / part).read_bytes().decode(errors="replace")
    with contextlib.suppress(OSError):
        for fd in (p / "fd").iterdir():
            with contextlib.suppress(OSError):
                yield os.readlink(fd)


def process_name(pid: int) -> str:
    with contextlib.suppress(OSError):
        return (
            (Path("/proc") / str(pid) / "cmdline")
            .read_bytes()
            .replace(b"\0", b" ")
            .decode(errors="replace")[:120]
        )
    return "?"


def _stop_processes_naming(marker: str, grace: float = 10.0) -> None:
    """SIGTERM, then SIGKILL, the processes that name ``marker`` (:func:`processes_marked`):
    this cluster's GCS, raylet, agents and workers (they all carry its temp dir). ``ray stop``
    would stop every Ray cluster on the machine, a developer's own included."""

    def pids() -> list[int]:
        return processes_marked(marker)

    for sig, wait in ((15, grace), (9, 5.0)):
        for pid in pids():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, sig)
        t_end = time.monotonic() + wait
        while pids() and time.monotonic() < t_end:
            time.sleep(0.2)
