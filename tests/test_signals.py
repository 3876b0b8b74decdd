"""Signals through the real command line: a run stopped by SIGINT/SIGTERM ends KILLED with exit
130/143 and no process left behind; one stopped by SIGKILL is closed KILLED by the next run, and
its loky workers do not outlive it."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.cli import TINY, mlflow_runs

pytestmark = pytest.mark.slow

STOPS = [signal.SIGINT, signal.SIGTERM]
# two scenarios of the suite: every stage and its signal handling are the same as with ten,
# the MPC references (the evaluation's work on the workers) a fifth
SUITE = ["scenario=[planar_quadrotor/nominal,planar_quadrotor/wind]"]
# data, evaluation: long enough and on 2 workers, so the signal meets busy workers
DATA = ["start_states.n=12", "start_states.seed=7", "n_jobs=2", *SUITE]
EVAL = ["eval.test.n=6", "eval.val.n=4", "n_jobs=2"]
TRAIN = ["train.epochs=2000"]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One cache per module: data generated once where data is not the stage under test."""
    return tmp_path_factory.mktemp("cache")


class Cli:
    """``python -m pimpcs`` in its own session (process group), its log read line by line."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        env = dict(os.environ, PIMPCS_PROGRESS="0", PYTHONWARNINGS="ignore")
        self.p = subprocess.Popen(
            [sys.executable, "-m", "pimpcs", *args],
            cwd=cwd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,  # Hydra logs to stdout, errors go to stderr
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []

    def wait_for(self, pattern: str, timeout: float = 300, after: int = 0) -> int:
        """Read until a line (index >= ``after``) matches; returns its index."""
        rx = re.compile(pattern)
        for i, line in enumerate(self.lines[after:], after):
            if rx.search(line):
                return i
        t_end = time.monotonic() + timeout
        assert self.p.stdout is not None
        while time.monotonic() < t_end:
            line = self.p.stdout.readline()
            if not line:
                break
            self.lines.append(line)
            if rx.search(line) and len(self.lines) - 1 >= after:
                return len(self.lines) - 1
        raise AssertionError(f"no line matching {pattern!r}:\n{self.log()[-3000:]}")

    def finish(self, timeout: float = 300) -> int:
        out, _ = self.p.communicate(timeout=timeout)
        self.lines += out.splitlines(keepends=True)
        return self.p.returncode

    def log(self) -> str:
        return "".join(self.lines)

    def run_id(self) -> str:
        m = re.search(r"MLflow run ([0-9a-f]{32})", self.log())
        assert m, self.log()[-3000:]
        return m.group(1)


def _procs() -> dict[int, tuple[int, int, str, str]]:
    """pid -> (ppid, process group, state, start time) of every process, from /proc."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        f = stat[stat.rindex(")") + 2 :].split()
        out[int(d.name)] = (int(f[1]), int(f[2]), f[0], f[19])
    return out


def _alive_in_group(pgid: int) -> list[int]:
    return [pid for pid, (_, g, st, _) in _procs().items() if g == pgid and st not in "ZX"]


def _workers(pid: int) -> dict[int, str]:
    """The loky workers (children running popen_loky_posix) of ``pid``, with their start times."""
    out = {}
    for c, (ppid, _, _, start) in _procs().items():
        if ppid != pid:
            continue
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes()
        except OSError:
            continue
        if b"popen_loky_posix" in cmd:
            out[c] = start
    return out


def _cpu_s(pid: int, tid: int | None = None) -> float:
    """CPU seconds (user + system) of process ``pid``, or of its thread ``tid``; 0 if gone.

    The waits below count the child's CPU time, not the clock, to stand for "it got this far
    in its work": on a loaded machine the clock runs on while the child waits for a core."""
    path = f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat"
    try:
        stat = Path(path).read_text()
    except OSError:
        return 0.0
    f = stat[stat.rindex(")") + 2 :].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _threads_cpu_s(pid: int) -> dict[int, float]:
    """CPU seconds of each thread of ``pid`` but its main thread."""
    try:
        tids = [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]
    except OSError:
        return {}
    return {t: _cpu_s(pid, t) for t in tids if t != pid}


def _solver_built(pid: int) -> bool:
    """``pid`` has built a CasADi NLP solver: its plugin (libcasadi_nlpsol_*) is mapped."""
    try:
        return "libcasadi_nlpsol_" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def _eventually(cond: Callable[[], bool], timeout: float) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.25)
    return cond()


def _wait_busy_workers(cli: Cli, n: int = 2, timeout: float = 300) -> dict[int, str]:
    """Wait until ``n`` loky workers solve: each has built its MPC (the CasADi plugin is mapped)
    and computed for 0.2 CPU-s since first seen here (a reused worker: on this stage's work)."""
    first: dict[int, float] = {}

    def busy() -> bool:
        ready = 0
        for w in _workers(cli.p.pid):
            c = _cpu_s(w)
            first.setdefault(w, c)
            ready += _solver_built(w) and c - first[w] >= 0.2
        return ready >= n

    assert _eventually(busy, timeout), (_workers(cli.p.pid), cli.log()[-3000:])
    return _workers(cli.p.pid)


def _wait_cpu(cli: Cli, cond: Callable[[], bool], what: str, timeout: float = 300) -> None:
    """Wait until ``cond`` (a CPU-time condition on ``cli``) holds while ``cli`` still runs."""
    ok = _eventually(lambda: cond() or cli.p.poll() is not None, timeout)
    assert ok, f"{what}: not reached in {timeout} s:\n{cli.log()[-3000:]}"
    assert cli.p.poll() is None, f"{what}: the command ended first:\n{cli.log()[-3000:]}"


def _reach(stage: str, cli: Cli, db: Path) -> None:
    """Block until ``cli`` is inside ``stage``."""
    if stage == "data":
        cli.wait_for(r"cache miss: rollouts/")
        if [a for a in cli.p.args if a.startswith("n_jobs=")][-1] == "n_jobs=1":
            # solving in this process: the signal meets CasADi. Awaited: the MPC is built and
            # the process has computed 0.5 CPU-s since the line (the build takes ~0.25)
            c0, pid = _cpu_s(cli.p.pid), cli.p.pid
            _wait_cpu(cli, lambda: _solver_built(pid) and _cpu_s(pid) - c0 >= 0.5, "solving")
        else:
            _wait_busy_workers(cli)
    elif stage == "train":
        cli.wait_for(r"Lyapunov profile P")
        run_id = cli.run_id()
        client, _ = mlflow_runs(db)
        assert _eventually(lambda: client.get_metric_history(run_id, "train/loss"), 300)
    elif stage == "lyapunov":
        cli.wait_for(r"cache miss: lyapunov/")
        # inside the Clarabel solve (~0.65 CPU-s on this data, after ~0.06 building the
        # problem): awaited, the fit's thread has computed 0.2 CPU-s since the line
        c0 = _threads_cpu_s(cli.p.pid)

        def in_solve() -> bool:
            now = _threads_cpu_s(cli.p.pid)
            return any(c - c0.get(t, 0.0) >= 0.2 for t, c in now.items())

        _wait_cpu(cli, in_solve, "the Lyapunov fit")
    elif stage == "logging":
        cli.wait_for(r"logging metrics and artifacts")
    elif stage == "eval":
        # the MPC references, on the workers: with 2 workers they start on a background thread
        # right after D (pipeline.references_in_background), while P is fitted and the network
        # trained
        i = cli.wait_for(r"dataset D: ")
        cli.wait_for(r"cache miss: rollouts/", after=i)
        _wait_busy_workers(cli)
    else:
        raise ValueError(stage)


def _status(db: Path, run_id: str) -> tuple[str, dict[str, str]]:
    client, _ = mlflow_runs(db)
    r = client.get_run(run_id)
    return r.info.status, r.data.tags


def _stop(stage: str, sig: signal.Signals, args: list[str], cwd: Path) -> Cli:
    """Start the command, signal it inside ``stage``, check exit code, run status, leftovers.

    SIGINT goes to the whole process group, as Ctrl-C in a terminal does (the workers get it
    too); SIGTERM and SIGKILL to the process only, as ``kill``, ``timeout`` or Slurm send them.
    """
    db = cwd / "mlflow.db"
    cli = Cli(args, cwd)
    try:
        _reach(stage, cli, db)
        workers = _workers(cli.p.pid)
        t0 = time.monotonic()
        if sig == signal.SIGINT:
            os.killpg(cli.p.pid, sig)
        else:
            cli.p.send_signal(sig)
        rc = cli.finish(timeout=300)
    finally:
        if cli.p.poll() is None:
            os.killpg(cli.p.pid, signal.SIGKILL)
    took = time.monotonic() - t0  # reported only: the exit code and run status show the stop
    pgid = cli.p.pid
    if sig == signal.SIGKILL:
        assert rc == -signal.SIGKILL
        assert _status(db, cli.run_id())[0] == "RUNNING"  # nobody could end it

        def workers_gone() -> bool:
            now = _procs()
            return not any(
                w in now and now[w][2] not in "ZX" and now[w][3] == t for w, t in workers.items()
            )

        assert workers, "no loky worker to watch"
        # bound, not timing: an orphaned loky worker finishes its chunk and idles 300 s
        assert _eventually(workers_gone, 120), workers
        gone = time.monotonic() - t0
        assert _eventually(lambda: not _alive_in_group(pgid), 120), _alive_in_group(pgid)
        print(
            f"{stage} {sig.name}: run RUNNING, its {len(workers)} workers gone after {gone:.1f} s"
        )
        return cli
    assert rc == 128 + sig, (sig.name, rc, cli.log()[-3000:])
    assert f"interrupted by {sig.name}" in cli.log()
    status, tags = _status(db, cli.run_id())
    assert status == "KILLED", (sig.name, status, tags.get("failure_reason"))
    assert tags["failure_reason"].startswith(f"interrupted by {sig.name}")
    assert _eventually(lambda: not _alive_in_group(pgid), 120), _alive_in_group(pgid)
    print(f"{stage} {sig.name}: exit {rc} {took:.1f} s after the signal, run {status}:", end=" ")
    print(tags["failure_reason"][:90])
    return cli


def _rerun(args: list[str], cwd: Path) -> Cli:
    cli = Cli(args, cwd)
    assert cli.finish(timeout=300) == 0, cli.log()[-3000:]
    assert _status(cwd / "mlflow.db", cli.run_id())[0] == "FINISHED"
    return cli


def test_data_stage(cache_dir: Path, tmp_path: Path) -> None:
    """SIGINT (solving in-process), SIGTERM, then SIGKILL while the workers generate D (no
    worker outlives the SIGKILLed parent: gone within 120 s, where an orphan idles 300 s); the
    same command then succeeds and closes the SIGKILLed run."""
    args = [*TINY, *DATA, f"cache_dir={cache_dir}"]
    # Ctrl-C during an MPC solve in this process (n_jobs=1): CasADi turns the KeyboardInterrupt
    # into a RuntimeError; it must still be KILLED, exit 130
    _stop("data", signal.SIGINT, [*args, "n_jobs=1"], tmp_path)
    _stop("data", signal.SIGTERM, args, tmp_path)
    killed = _stop("data", signal.SIGKILL, args, tmp_path)
    _rerun([*args, "train.epochs=1"], tmp_path)  # the next command on the store
    status, tags = _status(tmp_path / "mlflow.db", killed.run_id())
    assert status == "KILLED"
    assert tags["failure_reason"] == (
        f"process {killed.p.pid} on {tags['pimpcs.process.host']} is gone (found by a later run)"
    )
    _, runs = mlflow_runs(tmp_path / "mlflow.db")
    assert sorted(r.info.status for r in runs) == ["FINISHED", "KILLED", "KILLED", "KILLED"]


def test_train_and_eval_stages(cache_dir: Path, tmp_path: Path) -> None:
    """SIGTERM in training (in this process: SIGINT takes the same handler there), then SIGINT
    and SIGTERM in evaluation (MPC references on the workers: the process group, or the
    process alone); the evaluation command then succeeds on what the kills left in the
    cache."""
    base = [*TINY, *DATA, f"cache_dir={cache_dir}"]  # D and P from test_data_stage's cache
    _stop("train", signal.SIGTERM, [*base, *TRAIN], tmp_path)
    for sig in STOPS:
        _stop("eval", sig, [*base, *EVAL], tmp_path)
    _rerun([*base, *EVAL], tmp_path)
    _, runs = mlflow_runs(tmp_path / "mlflow.db")
    assert sorted(r.info.status for r in runs) == ["FINISHED"] + ["KILLED"] * 3


def test_sweep_stopped_by_sigterm(cache_dir: Path, tmp_path: Path) -> None:
    """SIGTERM to a sweep's launcher (Hydra joblib launcher, both jobs training): exit 143, the
    parent run and the jobs' runs KILLED, no process left."""
    args = [
        *TINY,
        *DATA,  # D, P and the references from test_data_stage's cache: prewarm only loads
        *TRAIN,
        f"cache_dir={cache_dir}",
        "+experiment=ablation",
        "controller=no7",
        "seed=0,1",
        "hydra.sweeper.ensemble=false",  # one job per run: two workers, each a job
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        "-m",
    ]
    db = tmp_path / "mlflow.db"
    cli = Cli(args, tmp_path)
    try:
        i = cli.wait_for(r"MLflow run [0-9a-f]{32}")
        cli.wait_for(r"MLflow run [0-9a-f]{32}", after=i + 1)
        client, _ = mlflow_runs(db, "ablation")

        def both_training() -> bool:
            ids = re.findall(r"MLflow run ([0-9a-f]{32})", cli.log())
            return all(client.get_metric_history(r, "train/loss") for r in ids)

        assert _eventually(both_training, 300)
        cli.p.send_signal(signal.SIGTERM)
        rc = cli.finish(timeout=300)
    finally:
        if cli.p.poll() is None:
            os.killpg(cli.p.pid, signal.SIGKILL)
    assert rc == 143, cli.log()[-3000:]
    _, runs = mlflow_runs(db, "ablation")
    by_role = {r.data.tags.get("role", "job"): [] for r in runs}
    for r in runs:
        by_role[r.data.tags.get("role", "job")].append(r)
    (parent,) = by_role["sweep_parent"]
    assert parent.info.status == "KILLED"
    assert parent.data.tags["failure_reason"] == "interrupted by SIGTERM"
    assert [r.info.status for r in by_role["job"]] == ["KILLED", "KILLED"]
    pgid = cli.p.pid
    assert _eventually(lambda: not _alive_in_group(pgid), 120), _alive_in_group(pgid)
    print(
        "sweep SIGTERM: exit 143, parent and jobs KILLED:",
        [r.data.tags["failure_reason"] for r in runs],
    )


def test_one_worker_sweep_stopped_after_its_first_job(cache_dir: Path, tmp_path: Path) -> None:
    """``hydra.launcher.n_jobs=1`` (joblib runs the jobs in the launcher's process, with its
    progress lines): SIGTERM once the first job has finished and the second has begun exits
    143 without a traceback (joblib's own progress line used to turn it into exit 1), the
    first run FINISHED, the second and the parent KILLED."""
    args = [
        *TINY,
        *DATA,
        # the first job trains to the end: a few seconds of training, still long enough that
        # the second job is running when its start is seen
        "train.epochs=300",
        f"cache_dir={cache_dir}",
        "+experiment=ablation",
        "controller=no1,no7",
        "hydra.sweeper.ensemble=false",
        "hydra.launcher.n_jobs=1",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        "-m",
    ]
    cli = Cli(args, tmp_path)
    try:
        i = cli.wait_for(r"MLflow run [0-9a-f]{32}")
        cli.wait_for(r"MLflow run [0-9a-f]{32}", after=i + 1)  # the second job has begun
        cli.p.send_signal(signal.SIGTERM)
        rc = cli.finish(timeout=300)
    finally:
        if cli.p.poll() is None:
            os.killpg(cli.p.pid, signal.SIGKILL)
    assert rc == 143 and "Traceback" not in cli.log(), cli.log()[-3000:]
    _, runs = mlflow_runs(tmp_path / "mlflow.db", "ablation")
    jobs = sorted((r for r in runs if "role" not in r.data.tags), key=lambda r: r.info.start_time)
    (parent,) = [r for r in runs if r.data.tags.get("role") == "sweep_parent"]
    assert [r.info.status for r in jobs] == ["FINISHED", "KILLED"]
    assert parent.info.status == "KILLED"


# The Lyapunov fit on 16 trajectories of 300 steps (4,800 pairs) with a required decrease
# takes a few seconds: long enough to be signalled inside the solve.
FIT = ["start_states.n=16", "start_states.seed=11", "sim.steps=300", "lyapunov.decrease=0.05"]
FIT += ["n_jobs=2", *SUITE]


def test_lyapunov_and_logging_stages(cache_dir: Path, tmp_path: Path) -> None:
    """SIGTERM inside the P fit (a C call that never yields to Python: served by waiting on it
    in a thread); the same command again gets past the fit and is stopped by SIGINT while
    metrics and artifacts are logged; then a clean rerun."""
    fit = [*TINY, f"cache_dir={cache_dir}", *FIT]
    cli = _stop("lyapunov", signal.SIGTERM, fit, tmp_path)
    assert "Lyapunov profile P (" not in cli.log()  # the fit had not finished
    cli = _stop("logging", signal.SIGINT, fit, tmp_path)
    assert "Lyapunov profile P (" in cli.log()  # the interrupted fit done by the next command
    _rerun(fit, tmp_path)
