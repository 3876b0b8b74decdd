"""A small content-addressed artifact cache: atomic, keyed by the settings that produce it.

An entry is a directory ``ROOT/NAME/KEY/`` written under a temporary name and renamed into place
only when complete, so a killed producer leaves no entry that could be read as valid. A file
lock per key makes concurrent requesters (parallel sweep workers) wait for one producer instead
of computing the same artifact many times.

Atomic writes do not protect against later damage (a truncated copy, a flipped bit, a full disk
at sync time), so every entry carries ``manifest.json`` (sha256 and size of each file) and is
verified before it is loaded. An entry that fails verification, whose ``load`` raises or whose
value the caller's ``validate`` rejects is *corrupt*: it is moved to ``ROOT/NAME/.corrupt/`` (kept
for inspection, never deleted) and regenerated under the same lock as a miss.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import fields, is_dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
COMPLETE = "_complete"
CORRUPT_DIR = ".corrupt"
MANIFEST_FORMAT = 1
_NOT_LISTED = {MANIFEST, COMPLETE}


class CorruptEntry(Exception):
    """An entry that must not be used; the message is the reason."""


def _fields(obj: Any) -> Any:
    """``dataclasses.asdict`` without the fields marked ``cache_key=False`` (how a result is
    computed, not what it is: e.g. the expert's solver backend)."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: _fields(getattr(obj, f.name))
            for f in fields(obj)
            if f.metadata.get("cache_key", True)
        }
    if isinstance(obj, (list, tuple)):
        return type(obj)(_fields(v) for v in obj)
    if isinstance(obj, dict):
        return {k: _fields(v) for k, v in obj.items()}
    return obj


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return {"__type__": type(obj).__name__, **_jsonable(_fields(obj))}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return obj


def cache_key(settings: Any) -> str:
    """Stable hash of (nested) dataclasses, dicts, lists and numbers."""
    blob = json.dumps(_jsonable(settings), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _entry_files(entry: Path) -> list[Path]:
    return sorted(
        p
        for p in entry.rglob("*")
        if p.is_file() and p.relative_to(entry).as_posix() not in _NOT_LISTED
    )


def build_manifest(entry: Path) -> dict[str, Any]:
    """sha256 and size of every file of ``entry`` (paths relative to it)."""
    files = {
        p.relative_to(entry).as_posix(): {"sha256": _sha256(p), "size": p.stat().st_size}
        for p in _entry_files(entry)
    }
    return {"format": MANIFEST_FORMAT, "files": files}


def write_manifest(entry: Path) -> None:
    """Write ``entry/manifest.json`` for the files now in ``entry``."""
    (entry / MANIFEST).write_text(json.dumps(build_manifest(entry), indent=1, sort_keys=True))


def verify_entry(entry: Path) -> None:
    """Raise :class:`CorruptEntry` unless ``entry`` is complete and matches its manifest."""
    if not (entry / COMPLETE).exists():
        raise CorruptEntry("no _complete marker")
    try:
        manifest = json.loads((entry / MANIFEST).read_text())
        files = manifest["files"]
        items = [(str(rel), int(m["size"]), str(m["sha256"])) for rel, m in files.items()]
    except FileNotFoundError:
        raise CorruptEntry("no manifest.json (written by an older version?)") from None
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise CorruptEntry(f"unreadable manifest.json: {e!r}") from None
    for rel, size, digest in items:
        p = entry / rel
        try:  # OSError too: the entry may be moved aside by a repairer while we read it
            if not p.is_file():
                raise CorruptEntry(f"missing file {rel}")
            actual = p.stat().st_size
            if actual != size:
                raise CorruptEntry(f"{rel}: size {actual} != {size} in the manifest")
            if _sha256(p) != digest:
                raise CorruptEntry(f"{rel}: sha256 differs from the manifest")
        except OSError as e:
            raise CorruptEntry(f"{rel}: unreadable: {e!r}") from None


def _fsync(path: Path, directory: bool = False) -> None:
    """Flush to disk, so a crash after the rename cannot leave a vouched-for empty file."""
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        if not directory:  # some file systems cannot fsync a directory; files must sync
            raise


class ArtifactCache:
    """Directory-per-entry cache under ``root``."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def path(self, name: str, key: str) -> Path:
        return self.root / name / key

    def _read(
        self,
        entry: Path,
        load: Callable[[Path], T],
        validate: Callable[[T], None] | None,
    ) -> T:
        """Verify, load and validate ``entry``; any failure is a :class:`CorruptEntry`."""
        verify_entry(entry)
        try:
            value = load(entry)
        except Exception as e:  # numpy/zip/json errors: the bytes matched but do not load
            raise CorruptEntry(f"load failed: {e!r}") from e
        if validate is not None:
            try:
                validate(value)
            except ValueError as e:
                raise CorruptEntry(f"rejected by validate: {e}") from e
        return value

    def _quarantine(self, entry: Path, key: str, reason: str) -> Path:
        """Move a corrupt entry aside (kept for inspection) and say so."""
        aside_dir = entry.parent / CORRUPT_DIR
        aside_dir.mkdir(exist_ok=True)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        aside = aside_dir / f"{key}-{stamp}"
        n = 1
        while aside.exists():
            aside, n = aside_dir / f"{key}-{stamp}-{n}", n + 1
        os.replace(entry, aside)
        log.warning(
            "cache entry %s is corrupt (%s): moved to %s, regenerating", entry, reason, aside
        )
        return aside

    def get_or_create(
        self,
        name: str,
        settings: Any,
        produce: Callable[[], T],
        save: Callable[[T, Path], None],
        load: Callable[[Path], T],
        validate: Callable[[T], None] | None = None,
    ) -> tuple[T, Path, bool]:
        """Load the entry for ``settings`` or produce, save and return it.

        ``validate(value)`` may raise ValueError to reject a value (loaded or just produced):
        a loaded one is treated as corrupt and regenerated; a produced one is never cached
        (else every later run would regenerate it), the ValueError propagates.
        Returns ``(value, entry_dir, hit)``.
        """
        key = cache_key(settings)
        final = self.path(name, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        if (final / COMPLETE).exists():
            try:  # lock-free fast path; a failure is re-checked and handled under the lock
                return self._read(final, load, validate), final, True
            except CorruptEntry as e:
                log.debug("cache entry %s failed its check (%s); taking the lock", final, e)
        with open(final.parent / f"{key}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # wait for any concurrent producer or repairer
            if final.exists():
                try:  # another process may have (re)produced it while we waited
                    return self._read(final, load, validate), final, True
                except CorruptEntry as e:
                    self._quarantine(final, key, str(e))
            log.info("cache miss: %s/%s, producing", name, key)
            value = produce()
            if validate is not None:
                try:
                    validate(value)
                except ValueError as e:
                    raise ValueError(f"produced value for {final} rejected: {e}") from e
            tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=final.parent))
            try:
                save(value, tmp)
                (tmp / "settings.json").write_text(
                    json.dumps(_jsonable(settings), indent=2, sort_keys=True)
                )
                for p in _entry_files(tmp):  # durable before the manifest vouches for them
                    _fsync(p)
                write_manifest(tmp)
                _fsync(tmp / MANIFEST)
                (tmp / COMPLETE).touch()
                _fsync(tmp, directory=True)
                os.replace(tmp, final)
                _fsync(final.parent, directory=True)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        return value, final, False
