"""MLflow at the edge: store resolution, experiment creation, run lifecycle, flattening.

The default store is SQLite (MLflow 3 refuses the old ``./mlruns`` file store) at an absolute
path; artifacts go to ``mlartifacts/`` beside the database. The experiment is created once by
the parent process before parallel workers start, avoiding creation races.

Every run is tagged with the process that owns it (``pimpcs.process.host``, ``.pid``,
``.pid_start``, ``.pid_ns``):
a run whose process was SIGKILLed (or lost with its machine) cannot end itself, so the next run
on the same host closes it KILLED (:func:`close_stale_runs`).
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import socket
import sqlite3
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from pimpcs.tracking.races import retry_insert_race
from pimpcs.util import interrupts

log = logging.getLogger(__name__)


def resolve_uri(uri: str | None, base: str | os.PathLike | None = None) -> str:
    """``None`` -> ``sqlite:///<base>/mlflow.db``; relative sqlite paths are made absolute."""
    base = Path(base or os.getcwd())
    if uri is None:
        return f"sqlite:///{(base / 'mlflow.db').resolve()}"
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        path = Path(uri[len("sqlite:///") :])
        if not path.is_absolute():
            return f"sqlite:///{(base / path).resolve()}"
    return uri


MLFLOW_TABLES = {"alembic_version", "experiments"}


class ForeignStore(ValueError):
    """A tracking store that is not MLflow's: another program's SQLite file, or not SQLite."""


def sqlite_file(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI, else None (servers, in-memory)."""
    if not uri.startswith("sqlite:///"):
        return None
    rest = uri[len("sqlite:///") :].split("?", 1)[0]
    return None if rest in ("", ":memory:") else Path(rest)


def store_tables(path: Path) -> set[str]:
    """The tables of an SQLite file, read only (``mode=ro``: never creates or changes it).

    Raises sqlite3.Error for a file that is not an SQLite database.
    """
    with contextlib.closing(sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)) as con:
        return {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}


def check_store(
    uri: str, key: str = "tracking.uri", must_exist: bool = False, value: str | None = None
) -> None:
    """Refuse an SQLite store that MLflow must not touch, before MLflow opens it.

    Valid: a missing or empty file (MLflow creates its schema; not with ``must_exist``), or a
    file holding MLflow's tables (``alembic_version`` and ``experiments``). Anything else (an
    Optuna study, another program's database, a file that is not SQLite) is a
    :class:`ForeignStore` naming ``key``, the value and what is valid: MLflow would add its
    tables to it. No-op for servers.
    """
    path = sqlite_file(uri)
    if path is None:
        return
    uri = value or uri  # as the user wrote it
    valid = "a new or empty file, or an MLflow SQLite store (e.g. sqlite:////abs/dir/mlflow.db)"
    if not path.exists():
        if must_exist:
            raise ForeignStore(f"{key}={uri!r} is invalid: no such file {path}; give {valid}")
        return
    if not path.is_file():
        raise ForeignStore(f"{key}={uri!r} is invalid: {path} is not a file; give {valid}")
    if path.stat().st_size == 0:
        if must_exist:
            raise ForeignStore(f"{key}={uri!r} is invalid: {path} is empty (no MLflow store)")
        return
    try:
        tables = store_tables(path)
    except sqlite3.Error as e:
        raise ForeignStore(
            f"{key}={uri!r} is invalid: {path} is not an SQLite database ({e}); give {valid}"
        ) from None
    if not tables and not must_exist:
        return
    if not MLFLOW_TABLES.issubset(tables):
        shown = ", ".join(sorted(tables)[:6]) + (", ..." if len(tables) > 6 else "")
        raise ForeignStore(
            f"{key}={uri!r} is invalid: {path} is another program's SQLite database "
            f"(tables: {shown or 'none'}), not an MLflow store; MLflow would add its tables "
            f"to it. Give {valid}"
        )


def artifact_root(uri: str) -> str | None:
    if uri.startswith("sqlite:///"):
        return (Path(uri[len("sqlite:///") :]).parent / "mlartifacts").as_uri()
    return None  # a tracking server decides


@contextlib.contextmanager
def _store_lock(uri: str) -> Iterator[None]:
    """An exclusive lock beside a SQLite store (``<db>.lock``); a no-op for servers."""
    if not uri.startswith("sqlite:///"):
        yield
        return
    db = Path(uri[len("sqlite:///") :])
    db.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{db}.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        yield


# The experiment's kind as MLflow 3 records it. The 3.18 UI does not read it to choose its page
# (the browser's GenAI / model-training toggle does, default GenAI): the links of
# ``python -m pimpcs.ui`` carry ``workflowType=machine_learning`` (run_record.runs_view_url).
EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")
PROCESS_PREFIX = "pimpcs.process."


def experiment_tags(
    name: str,
    kind: str = "ablation",
    objectives: tuple[str, ...] = (),
    params: tuple[str, ...] = (),
) -> dict[str, str]:
    """What every pimpcs experiment carries: its MLflow kind, its description, its pimpcs
    kind (ablation, dose, ...) and that kind's saved runs views."""
    # mlflow and scipy are imported where used: a command's config check and --help run without them
    # (docs/development.md, Imports)
    from pimpcs.tracking.run_record import KIND_TAG, experiment_description, view_tags

    return {
        EXPERIMENT_KIND[0]: EXPERIMENT_KIND[1],
        "mlflow.note.content": experiment_description(name),
        KIND_TAG: kind,
        **view_tags(kind, objectives, int(time.time() * 1000), params),
    }


def ensure_experiment(
    uri: str, name: str, kind: str | None = None, default_kind: str | None = None
) -> str:
    """Create (once) or fetch the experiment; returns its id. ``kind``: what the experiment
    is (:data:`pimpcs.tracking.run_record.KINDS`, its runs view); None keeps the one it has,
    else ``default_kind`` (a peer's run: ``peers``), else an ablation.

    Every writer (run, sweep, tuning driver) comes through here first, so this is where a new
    SQLite store is created: under an exclusive file lock, because MLflow creates and migrates
    its schema without one and two processes starting together on a new file leave it
    half-migrated ("Online migration expected to match one row") for good.
    """
    import mlflow
    from mlflow.exceptions import MlflowException

    check_store(uri)  # never let MLflow add its tables to another program's database
    with _store_lock(uri):
        check_store(uri)  # and not to one created meanwhile
        client = mlflow.MlflowClient(tracking_uri=uri)
        exp = client.get_experiment_by_name(name)  # the first call creates/migrates the schema
    from pimpcs.tracking.run_record import KIND_TAG, changed_tags, view_columns

    if exp is not None:
        kind = kind or exp.tags.get(KIND_TAG) or default_kind or "ablation"
        objectives, params = view_columns(exp.tags)
        want = experiment_tags(name, kind, objectives, params)
        # made before a tag was set, or another version's view: the current one
        for k, v in changed_tags(exp.tags, want).items():
            retry_insert_race(client.set_experiment_tag, exp.experiment_id, k, v)
        return exp.experiment_id
    root = artifact_root(uri)
    try:
        return client.create_experiment(
            name,
            artifact_location=f"{root}/{name}" if root else None,
            tags=experiment_tags(name, kind or default_kind or "ablation"),
        )
    except MlflowException:  # created concurrently by another process
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def flatten(d: Any, prefix: str = "") -> dict[str, str]:
    """Nested dict/list -> ``{"a.b": "value"}`` for MLflow params (values capped at 500 chars)."""
    out: dict[str, str] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            if str(k).startswith("_"):
                continue
            out |= flatten(v, f"{prefix}{k}.")
        return out
    out[prefix[:-1]] = str(d)[:500]
    return out


# ---- which process owns a run ---------------------------------------------------------------


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def _proc_stat(pid: int) -> tuple[str, str] | None:
    """``(state, start time in clock ticks since boot)`` from ``/proc/<pid>/stat`` (Linux)."""
    stat = _read(f"/proc/{pid}/stat")
    if stat is None:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()  # the name may hold spaces and parentheses
    return fields[0], fields[19]


def _pid_ns() -> str | None:
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return None


def _start_id(pid: int) -> str | None:
    """When ``pid`` started, as ``<boot id>:<ticks since boot>``: a pid with another start id is
    another process (pids are reused), and another boot id means the machine rebooted."""
    boot, stat = _read("/proc/sys/kernel/random/boot_id"), _proc_stat(pid)
    return f"{boot}:{stat[1]}" if boot and stat else None


def process_tags(pid: int | None = None) -> dict[str, str]:
    """Tags naming the process that owns a run (under ``PROCESS_PREFIX``): ``host``, ``pid`` and
    where known (Linux) its start (``pid_start``) and pid namespace (``pid_ns``: containers
    sharing a hostname)."""
    pid = os.getpid() if pid is None else pid
    tags = {"host": socket.gethostname(), "pid": str(pid)}
    start, ns = _start_id(pid), _pid_ns()
    if start:
        tags["pid_start"] = start
    if ns:
        tags["pid_ns"] = ns
    return {PROCESS_PREFIX + k: v for k, v in tags.items()}


def _owner(tags: Mapping[str, str]) -> dict[str, str]:
    """The process tags without their prefix (runs logged before the prefix: as they are)."""
    n = len(PROCESS_PREFIX)
    own = {k[n:]: v for k, v in tags.items() if k.startswith(PROCESS_PREFIX)}
    return own or {k: tags[k] for k in ("host", "pid", "pid_start", "pid_ns") if k in tags}


def process_gone(tags: Mapping[str, str]) -> bool:
    """Whether the process named by :func:`process_tags` on *this* host has certainly ended.

    Unknown means alive: another host, another pid namespace or no pid leaves a run alone.
    """
    tags = _owner(tags)
    if tags.get("host") != socket.gethostname():
        return False
    ns = _pid_ns()
    if tags.get("pid_ns") and ns and tags["pid_ns"] != ns:
        return False  # another container with our hostname: its pids are not ours to judge
    try:
        pid = int(tags["pid"])
    except (KeyError, ValueError):
        return False
    recorded, now = tags.get("pid_start"), _start_id(pid)
    boot = _read("/proc/sys/kernel/random/boot_id")
    if recorded and boot and not recorded.startswith(f"{boot}:"):
        return True  # the machine rebooted since
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        pass  # alive, another user's
    stat = _proc_stat(pid)
    if stat is not None and stat[0] in ("Z", "X"):
        return True  # exited, not yet reaped
    return bool(recorded and now and recorded != now)  # the pid now belongs to another process


def close_stale_runs(uri: str, experiment_id: str) -> list[str]:
    """Mark KILLED the runs of the experiment left RUNNING by a process of this host that is
    gone (SIGKILL, OOM killer, power loss); returns their ids. Other hosts' runs are left alone."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    host = socket.gethostname()
    closed: list[str] = []
    for key in (f"tags.`{PROCESS_PREFIX}host`", "tags.host"):  # (the second: older runs)
        query = f"attributes.status = 'RUNNING' and {key} = '{host}'"
        closed += _close_gone(client, experiment_id, query)
    return closed


def _close_gone(client: Any, experiment_id: str, query: str) -> list[str]:
    closed: list[str] = []
    token = None
    while True:
        page = client.search_runs([experiment_id], query, max_results=1000, page_token=token)
        for r in page:
            tags = _owner(r.data.tags)
            if r.info.status != "RUNNING" or not process_gone(tags):
                continue
            reason = (
                f"process {tags.get('pid')} on {tags.get('host')} is gone (found by a later run)"
            )
            try:
                client.set_tag(r.info.run_id, "failure_reason", reason)
                client.set_terminated(r.info.run_id, "KILLED")
            except Exception as e:  # closed concurrently by another command: fine
                log.debug("closing stale run %s: %s", r.info.run_id, e)
                continue
            log.warning("run %s was left RUNNING: %s; marked KILLED", r.info.run_id, reason)
            closed.append(r.info.run_id)
        token = page.token
        if not token:
            return closed


@contextlib.contextmanager
def tracked_run(
    uri: str,
    experiment: str,
    run_name: str | None = None,
    tags: dict[str, str] | None = None,
    parent_run_id: str | None = None,
    default_kind: str | None = None,
) -> Iterator[Any]:
    """An MLflow run that ends FINISHED, FAILED with ``failure_reason`` on an exception, or KILLED
    when a signal stopped it (:class:`pimpcs.util.interrupts.Interrupted`, KeyboardInterrupt, or any
    exception escaping after a signal arrived); never left RUNNING by this process.

    Before the run starts, runs that dead processes of this host left RUNNING are closed KILLED.
    Creating and ending the run are shielded from signals (held back, raised right after), so a
    signal cannot leave a run created but not yet guarded.
    """
    import mlflow

    mlflow.set_tracking_uri(uri)
    exp_id = ensure_experiment(uri, experiment, default_kind=default_kind)
    try:
        close_stale_runs(uri, exp_id)
    except Exception as e:  # best effort: repairing others' runs must not stop this one
        log.warning("could not look for runs left RUNNING by dead processes: %s", e)
    all_tags = {**(tags or {}), **process_tags()}
    if parent_run_id:
        all_tags["mlflow.parentRunId"] = parent_run_id
    with interrupts.shielded():
        run = mlflow.start_run(experiment_id=exp_id, run_name=run_name, tags=all_tags)
    try:
        interrupts.check()  # a signal held back while the run was being created
        yield run
    except BaseException as e:
        signum = interrupts.signal_of(e)
        if signum is None:
            status, reason = "FAILED", f"{type(e).__name__}: {e}"
        elif isinstance(e, interrupts.Interrupted):
            status, reason = "KILLED", str(e)
        else:
            status, reason = "KILLED", f"interrupted by {interrupts.signal_name(signum)}"
            if not isinstance(e, KeyboardInterrupt):  # e.g. what CasADi made of it
                reason += f" (surfaced as {type(e).__name__}: {e})"
        with interrupts.shielded():
            with contextlib.suppress(Exception):
                mlflow.set_tag("failure_reason", reason[:5000])
            mlflow.end_run(status=status)
        raise
    else:
        with interrupts.shielded():
            mlflow.end_run(status="FINISHED")
