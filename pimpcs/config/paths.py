"""Where a run writes, checked before it starts: the MLflow store and writable folders."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

from hydra.utils import to_absolute_path

from pimpcs.config.nodes import ConfigError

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
    """A URI MLflow can use, and for SQLite a directory that exists and is writable."""
    if t.uri is None:
        return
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
        from pimpcs.tracking.store import ForeignStore, check_store

        try:  # an Optuna study or any other program's database: MLflow must not touch it
            check_store(f"sqlite:///{path}", value=t.uri)
        except ForeignStore as e:
            raise ConfigError(str(e)) from None


def writable_dir(key: str, value: str) -> Path:
    """``value`` as an absolute directory this process can create files in, checked by creating
    a temporary file in it or, where it does not exist yet, in its nearest existing ancestor
    (where its folders would be made: root passes ``os.access`` everywhere, even under /proc).
    Nothing is created, so concurrent first users of a new directory never race with the
    check. ConfigError names ``key`` otherwise."""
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
    from pimpcs.tracking.store import resolve_uri, sqlite_file
    from pimpcs.util.outputs import Source, sqlite_store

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
    from pimpcs.util.outputs import OutputClash, check_outputs

    try:
        check_outputs(outputs, sources)
    except OutputClash as e:
        raise ConfigError(str(e)) from None
