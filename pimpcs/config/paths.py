"""Where a run writes, checked before it starts: the MLflow store and writable folders."""

from __future__ import annotations

import socket
import sqlite3
import tempfile
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from hydra.utils import to_absolute_path

from pimpcs.config.nodes import ConfigError
from pimpcs.tracking.store import ForeignStore, check_store, resolve_uri, sqlite_file
from pimpcs.util.outputs import OutputClash, Source, check_outputs, sqlite_store

TRACKING_SCHEMES = ("sqlite", "http", "https", "postgresql", "postgresql+psycopg2", "mysql")


@dataclass(frozen=True)
class Tracking:
    """MLflow tracking; the URI is checked here so a bad one fails before any run exists."""

    enabled: bool = True
    uri: str | None = None
    experiment: str = "pimpcs"
    parent_run_id: str | None = None
    register_model: str | None = None  # also a version of this registered model (the registry)


def check_tracking(t: Tracking) -> None:
    """A URI MLflow can use (for SQLite a directory that exists and is writable, for a server
    one that answers), a registered-model name MLflow accepts, and a parent run that exists:
    all before the run's work, not after it."""
    if t.register_model is not None:
        _check_model_name(t.register_model)
    if t.uri is not None:
        _check_uri(t)
    if t.parent_run_id is not None:
        _check_parent(t)


def _check_model_name(name: str) -> None:
    # mlflow is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    from mlflow.exceptions import MlflowException
    from mlflow.utils.validation import _validate_model_name  # MLflow's own rule

    why = None
    try:
        _validate_model_name(name)
    except MlflowException as e:
        why = e.message
    if why is None and len(name) > 256:  # the model registry's name column
        why = f"{len(name)} characters; at most 256"
    if why is not None:
        raise ConfigError(
            f"tracking.register_model={name!r} is invalid: {why} (a registered model's name: "
            "no '/' or ':', at most 256 characters)"
        )


def _check_parent(t: Tracking) -> None:
    """The parent run exists in the store (read only for SQLite: a missing store has none)."""
    uri = resolve_uri(t.uri)
    db = sqlite_file(uri)
    found: bool | None = None
    if db is not None:
        found = False
        if db.is_file() and db.stat().st_size:
            try:
                with sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True) as con:
                    row = con.execute(
                        "SELECT lifecycle_stage FROM runs WHERE run_uuid = ?", (t.parent_run_id,)
                    ).fetchone()
                con.close()
                found = row is not None and row[0] == "active"
            except sqlite3.Error:
                found = False
    else:
        import mlflow
        from mlflow.exceptions import MlflowException

        try:
            found = mlflow.MlflowClient(uri).get_run(t.parent_run_id).info.lifecycle_stage == (
                "active"
            )
        except MlflowException:
            found = False
    if not found:
        raise ConfigError(
            f"tracking.parent_run_id={t.parent_run_id!r} is invalid: no such (active) run in "
            f"{t.uri or uri}; give the id of a run of this store, or leave it null"
        )


def _check_uri(t: Tracking) -> None:
    scheme = t.uri.split("://", 1)[0] if "://" in t.uri else ""
    if scheme not in TRACKING_SCHEMES:
        raise ConfigError(
            f"tracking.uri={t.uri!r} is invalid: its scheme must be one of "
            f"{list(TRACKING_SCHEMES)} (e.g. sqlite:////abs/path/mlflow.db or http://host:5000)"
        )
    if scheme == "sqlite":
        path = Path(to_absolute_path(t.uri[len("sqlite:///") :]))
        if path.exists() and not path.is_file():
            raise ConfigError(f"tracking.uri={t.uri!r} is invalid: {path} is not a file")
        try:  # the real test of a writable directory (root passes os.access on /proc)
            with tempfile.TemporaryFile(dir=path.parent):
                pass
        except OSError as e:
            raise ConfigError(
                f"tracking.uri={t.uri!r} is invalid: cannot create files in {path.parent} "
                f"({e.strerror}); give a writable path, e.g. sqlite:////abs/dir/mlflow.db"
            ) from None
        try:  # an Optuna study or any other program's database: MLflow must not touch it
            check_store(f"sqlite:///{path}", value=t.uri)
        except ForeignStore as e:
            raise ConfigError(str(e)) from None
    elif scheme in ("http", "https"):  # MLflow's client retries a closed port for minutes
        u = urlsplit(t.uri)
        try:
            port = u.port or (443 if scheme == "https" else 80)
            socket.create_connection((u.hostname, port), timeout=5).close()
        except (OSError, ValueError) as e:
            raise ConfigError(
                f"tracking.uri={t.uri!r} is invalid: no tracking server answers there "
                f"({getattr(e, 'strerror', None) or e}); start it or give another URI"
            ) from None


def writable_dir(key: str, value: str) -> Path:
    """``value`` as an absolute directory this process can create files in, checked by creating
    a temporary file in it or, where it does not exist yet, in its nearest existing ancestor
    (where its folders would be made: root passes ``os.access`` everywhere, even under /proc).
    Nothing is created, so concurrent first users of a new directory never race with the
    check. ConfigError names ``key`` otherwise."""
    if not str(value).strip():
        raise ConfigError(
            f"{key}={value!r} is invalid: an empty path would mean the launch directory; give "
            "a folder (e.g. .cache/pimpcs)"
        )
    d = Path(to_absolute_path(str(value)))
    if d.exists() and not d.is_dir():
        raise ConfigError(f"{key}={value!r} is invalid: {d} is not a directory")
    p = d
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise ConfigError(f"{key}={value!r} is invalid: {p} is not a directory")
    try:
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as e:
        raise ConfigError(
            f"{key}={value!r} is invalid: cannot create files in {p} ({e.strerror}); "
            f"give a writable directory"
        ) from None
    return d


def writable_file(key: str, value: str) -> Path:
    """``value`` as a file path that can be written: not a directory, its folder writable."""
    if not str(value).strip():
        raise ConfigError(f"{key}={value!r} is invalid: an empty path; give a file path")
    f = Path(to_absolute_path(str(value)))
    if f.is_dir():
        raise ConfigError(f"{key}={value!r} is invalid: {f} is a directory; give a file path")
    if f.exists():
        try:
            with open(f, "a"):
                pass
        except OSError as e:
            raise ConfigError(
                f"{key}={value!r} is invalid: cannot write {f} ({e.strerror})"
            ) from None
        return f
    writable_dir(key, str(f.parent))
    return f


def store_sources(cache_dir: str | None, tracking_uri: str | None, tracking_key: str) -> list:
    """The stores a command uses, as :class:`pimpcs.util.outputs.Source`: the artifact cache
    (its whole folder) and the MLflow store (``tracking_uri``; None: ``./mlflow.db``, the
    default every command resolves) with its companions and ``mlartifacts/``."""
    out = []
    if cache_dir:
        d = Path(to_absolute_path(str(cache_dir)))
        out.append(Source("cache_dir", str(cache_dir), d.resolve(), "store"))
    db = sqlite_file(resolve_uri(tracking_uri))
    if db is not None:
        shown = tracking_uri or "sqlite:///./mlflow.db (the default)"
        out.append(sqlite_store(tracking_key, shown, db, mlflow=True))
    return out


def check_writes(outputs: list, sources: list) -> None:
    """:func:`pimpcs.util.outputs.check_outputs` as a :class:`ConfigError` (exit 2 at start)."""
    try:
        check_outputs(outputs, sources)
    except OutputClash as e:
        raise ConfigError(str(e)) from None
