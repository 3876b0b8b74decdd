"""What a command writes, checked against what it reads and the stores it uses, and written
atomically.

Every command names its outputs (a file or a folder, by their option) and the files, folders
and stores it reads or owns (a controller folder, an MLflow or Optuna SQLite store, a cache).
:func:`check_outputs` refuses, before any work, an output that is one of them, lies inside a
store's own files (an SQLite database, its ``-wal``/``-shm``/``.lock`` companions, MLflow's
``mlartifacts/``), or is a folder that holds one of them (a folder output is written into, so
its files may be replaced). Paths are compared after resolving symlinks, and files also by
device and inode (hard links). The error names both options.

:func:`atomic_write` writes to a temporary file in the target's folder and renames it into
place (``os.replace``: atomic on POSIX), so a crash or a signal never leaves a half-written
output and a reader sees the old file or the new one.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

# files SQLite and pimpcs keep beside a database: writing any of them damages the store
SQLITE_COMPANIONS = ("-wal", "-shm", "-journal", ".lock")


class OutputClash(ValueError):
    """An output path that would overwrite or sit inside something the command reads or owns."""


@dataclass(frozen=True)
class Source:
    """Something a command reads or owns: ``key`` its option as the user writes it (e.g.
    ``controller_dir``, ``tracking.uri``), ``value`` as given, ``path`` the file or folder.
    ``kind`` is ``file``, ``dir`` (a folder the command reads; a file output in it is fine
    unless it is one of ``members``) or ``store`` (a database file, with its companions and,
    for MLflow, the artifact folder beside it, in ``members``)."""

    key: str
    value: str
    path: Path
    kind: str = "file"
    members: tuple[Path, ...] = ()


def _real(p: str | os.PathLike) -> Path:
    return Path(os.path.realpath(os.path.abspath(os.fspath(p))))


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def sqlite_store(key: str, value: str, db: str | os.PathLike, mlflow: bool = False) -> Source:
    """An SQLite store ``db`` as a :class:`Source`: the file, its companions and, for an MLflow
    store, ``mlartifacts/`` beside it (where pimpcs puts the runs' artifacts)."""
    db = _real(db)
    members = tuple(db.with_name(db.name + s) for s in SQLITE_COMPANIONS)
    if mlflow:
        members += (db.parent / "mlartifacts",)
    return Source(key, value, db, "store", members)


def read_file(key: str, value: str, path: str | os.PathLike) -> Source:
    return Source(key, value, _real(path), "file")


def read_dir(
    key: str, value: str, path: str | os.PathLike, files: tuple[str, ...] | None = None
) -> Source:
    """A folder the command reads: its ``files`` (names in it; default every file there now)
    may not be written, nor may the folder itself be an output folder."""
    d = _real(path)
    if files is None:
        files = tuple(p.name for p in d.iterdir()) if d.is_dir() else ()
    return Source(key, value, d, "dir", tuple(d / f for f in files))


@dataclass(frozen=True)
class Output:
    """A path a command writes: ``key`` its option, ``value`` as given, ``path``; a folder
    output (``kind="dir"``) lists the ``names`` it writes in it (``"*"``: any name, e.g. a
    folder the command fills with artifacts of its choosing)."""

    key: str
    value: str
    path: str | os.PathLike
    kind: str = "file"
    names: tuple[str, ...] = ()


def _protected(src: Source) -> list[Path]:
    return [src.path, *src.members] if src.kind != "dir" else list(src.members)


def _written(out: Output) -> tuple[Path, list[Path]]:
    root = _real(out.path)
    if out.kind == "file":
        return root, [root]
    return root, [root / n for n in out.names if n != "*"]


def _clash(out: Output, src: Source) -> Path | None:
    root, files = _written(out)
    for p in _protected(src):
        for f in files:  # a file written onto, or inside, a protected path (mlartifacts/)
            if f == p or _same_file(f, p) or _inside(f, p):
                return p
        if out.kind == "dir" and _inside(root, p):
            return p  # a folder output inside a store's own folder
        if out.kind == "dir" and "*" in out.names and _inside(p, root):
            return p  # a folder of any names holding a protected file
    if out.kind == "dir" and "*" in out.names and _inside(root, src.path) and src.kind == "dir":
        return src.path  # written into the folder the command reads
    return None


def check_outputs(outputs: list[Output], sources: list[Source]) -> None:
    """Refuse outputs that would destroy a source: a file output onto a source file, a store
    or a store's companion or artifact folder; a folder output whose files are one of them.
    Raises :class:`OutputClash` naming the output's option and value, the source's option
    and value, and what is valid. Outputs are also checked against each other."""
    seen: list[tuple[Output, list[Path]]] = []
    for out in outputs:
        for src in sources:
            hit = _clash(out, src)
            if hit is not None:
                what = {"store": "the store of", "dir": "read from", "file": "read by"}[src.kind]
                raise OutputClash(
                    f"{out.key}={out.value!r} is invalid: it would overwrite {hit}, {what} "
                    f"{src.key}={src.value!r}; give an output path outside what the command "
                    f"reads and the stores it uses"
                )
        files = _written(out)[1]
        for other, ofiles in seen:
            if set(files) & set(ofiles):
                raise OutputClash(
                    f"{out.key}={out.value!r} is invalid: it writes the same file as "
                    f"{other.key}={other.value!r}; give each output its own path"
                )
        seen.append((out, files))


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` to write; renamed onto ``path`` when the block ends
    without an exception, removed otherwise (the old ``path``, if any, is never touched)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def atomic_write(path: str | os.PathLike, data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    return Path(path)
