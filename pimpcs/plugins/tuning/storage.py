"""A study's storage: the URL, SQLite's locks and timeouts, PostgreSQL's first-use lock, and an
Optuna ``RDBStorage`` across the Optuna versions pimpcs supports.

Studies live in their own storage (SQLite ``optuna.db`` in the launch directory by default,
separate from MLflow's) and resume by name.
"""

from __future__ import annotations

import contextlib
import inspect
import sqlite3
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pimpcs.tracking.store import store_tables

try:
    import fcntl
except ImportError:  # not POSIX: sqlite storages are created without the lock
    fcntl = None  # type: ignore[assignment]

if TYPE_CHECKING:
    import optuna

SQLITE_TIMEOUT_S = 60.0  # how long an SQLite connection waits for another process's write lock
OPTUNA_TABLES = {"studies", "trials", "version_info"}


def default_storage(base: str | Path | None = None) -> str:
    return f"sqlite:///{(Path(base or Path.cwd()) / 'optuna.db').resolve()}"


def sqlite_path(url: str) -> Path | None:
    """The database file of an SQLite URL (relative to the cwd, as SQLite opens it), else None.

    None also for in-memory SQLite: there is no file to lock or to look for.
    """
    # optuna and sqlalchemy are imported where used: a command's config check and --help run without
    # them (docs/development.md, Imports)
    from sqlalchemy.engine import make_url

    u = make_url(url)
    if u.get_backend_name() != "sqlite" or u.database in (None, "", ":memory:"):
        return None
    return Path(u.database)


class ForeignStorage(ValueError):
    """A study storage that is not Optuna's: another program's SQLite file, or not SQLite."""


def check_study_storage(url: str, key: str = "hydra.sweeper.storage") -> None:
    """Refuse, before Optuna opens it, an SQLite storage Optuna must not adopt: valid are a
    missing or empty file, an SQLite file without tables, or one holding Optuna's tables
    (``studies``, ``trials``, ``version_info``). Another program's database (MLflow's store
    included) or a file that is not SQLite raises :class:`ForeignStorage` naming ``key``, the
    value and what is valid; the file is opened read only, so it is left byte for byte as it
    was. No-op for servers (PostgreSQL, MySQL)."""
    from sqlalchemy.exc import ArgumentError

    valid = "a new or empty file, or an Optuna storage (e.g. sqlite:///optuna.db)"
    try:
        path = sqlite_path(url)
    except ArgumentError:
        raise ForeignStorage(
            f"{key}={url!r} is invalid: not a database URL; give {valid}"
        ) from None
    if path is None or not path.exists():
        return
    if not path.is_file():
        raise ForeignStorage(f"{key}={url!r} is invalid: {path} is not a file; give {valid}")
    if path.stat().st_size == 0:
        return
    try:
        tables = store_tables(path)  # read only: the file is left as it was
    except sqlite3.Error as e:
        raise ForeignStorage(
            f"{key}={url!r} is invalid: {path} is not an SQLite database ({e}); give {valid}"
        ) from None
    if tables and not OPTUNA_TABLES.issubset(tables):
        shown = ", ".join(sorted(tables)[:6]) + (", ..." if len(tables) > 6 else "")
        raise ForeignStorage(
            f"{key}={url!r} is invalid: {path} is another program's SQLite database (tables: "
            f"{shown}), not an Optuna storage; Optuna would add its tables to it. Give {valid}"
        )


@contextlib.contextmanager
def first_use_lock(url: str) -> Iterator[None]:
    """Serialise opening (and so creating) an SQLite study storage across processes.

    Optuna creates its schema (tables, version row, alembic stamp) in several transactions the
    first time an ``RDBStorage`` opens a file; processes doing that at once on a new file fail
    with 'table already exists' or a UNIQUE constraint and can leave the schema half made. An
    exclusive ``flock`` on ``<db>.lock`` lets one process create it and the others find it done.
    The lock is a separate file because closing any descriptor of the database file itself
    would drop SQLite's own POSIX locks in this process. A new file is switched to WAL, so the
    drivers' heartbeats and reads do not block each other (SQLite is for one machine anyway).
    Concurrent ``CREATE TABLE`` of one name can fail on PostgreSQL too (a unique violation in
    its catalog): there a session-level advisory lock on the server does what ``flock`` does.
    No-op for other databases and where ``fcntl`` is missing.
    """
    from sqlalchemy.engine import make_url

    if make_url(url).get_backend_name() == "postgresql":
        with _pg_advisory_lock(url):
            yield
        return
    path = sqlite_path(url)
    if path is None or fcntl is None:
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not path.exists() or path.stat().st_size == 0:
                with contextlib.closing(sqlite3.connect(path, timeout=SQLITE_TIMEOUT_S)) as con:
                    con.execute("PRAGMA journal_mode=WAL")
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


PG_LOCK_KEY = 0x70696D7063  # "pimpc": the advisory lock id of a study storage's first use


@contextlib.contextmanager
def _pg_advisory_lock(url: str) -> Iterator[None]:
    """Hold PostgreSQL's advisory lock ``PG_LOCK_KEY`` on the storage's database meanwhile."""
    import sqlalchemy as sa
    from sqlalchemy.pool import NullPool

    engine = sa.create_engine(url, poolclass=NullPool)
    try:
        with engine.connect() as con:
            con.execute(sa.text("SELECT pg_advisory_lock(:k)"), {"k": PG_LOCK_KEY})
            try:
                yield
            finally:
                con.execute(sa.text("SELECT pg_advisory_unlock(:k)"), {"k": PG_LOCK_KEY})
    finally:
        engine.dispose()


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """Silence Optuna's experimental/deprecation notices for the heartbeat API we rely on, and
    its note that heartbeats are meant for ``Study.optimize`` (we beat for ask-and-tell)."""
    import optuna

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        warnings.filterwarnings("ignore", message="Heartbeat of storage")
        yield


def retry_class() -> type:
    """Optuna's retry callback: ``RetryHeartbeatStaleTrialCallback`` from 4.9 (where
    ``RetryFailedTrialCallback`` became its deprecated alias), else ``RetryFailedTrialCallback``."""
    import optuna.storages as st

    return getattr(st, "RetryHeartbeatStaleTrialCallback", None) or st.RetryFailedTrialCallback


def rdb_storage(
    url: str,
    *,
    heartbeat_interval: int | None = None,
    grace_period: int | None = None,
    stale_trial_callback: Any = None,
    create_tables: bool = True,
) -> optuna.storages.RDBStorage:
    """An ``RDBStorage`` with SQLite's busy timeout and, if given, heartbeat and retry.

    The callback keyword is ``heartbeat_stale_trial_callback`` from Optuna 4.9 (where
    ``failed_trial_callback`` was deprecated), else ``failed_trial_callback``. With
    ``create_tables=False`` an existing storage is opened without creating tables (Optuna >= the
    version that has ``skip_table_creation``); callers check for the tables first anyway.
    """
    import optuna

    params = inspect.signature(optuna.storages.RDBStorage.__init__).parameters
    kwargs: dict[str, Any] = {}
    if sqlite_path(url) is not None:
        kwargs["engine_kwargs"] = {"connect_args": {"timeout": SQLITE_TIMEOUT_S}}
    if stale_trial_callback is not None:
        key = (
            "heartbeat_stale_trial_callback"
            if "heartbeat_stale_trial_callback" in params
            else "failed_trial_callback"
        )
        kwargs[key] = stale_trial_callback
    if not create_tables and "skip_table_creation" in params:
        kwargs["skip_table_creation"] = True
    with quiet():
        return optuna.storages.RDBStorage(
            url, heartbeat_interval=heartbeat_interval, grace_period=grace_period, **kwargs
        )
