"""A small content-addressed artifact cache: atomic, keyed by the settings that produce it.

An entry is a directory ``ROOT/NAME/KEY/`` written under a temporary name and renamed into place
only when complete, so a killed producer leaves no entry that could be read as valid. A file
lock per key makes concurrent requesters (parallel sweep workers) wait for one producer instead
of computing the same artifact many times.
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
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
log = logging.getLogger(__name__)


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return {"__type__": type(obj).__name__, **_jsonable(asdict(obj))}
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


class ArtifactCache:
    """Directory-per-entry cache under ``root``."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def path(self, name: str, key: str) -> Path:
        return self.root / name / key

    def get_or_create(
        self,
        name: str,
        settings: Any,
        produce: Callable[[], T],
        save: Callable[[T, Path], None],
        load: Callable[[Path], T],
    ) -> tuple[T, Path, bool]:
        """Load the entry for ``settings`` or produce, save and return it.

        Returns ``(value, entry_dir, hit)``.
        """
        key = cache_key(settings)
        final = self.path(name, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        if (final / "_complete").exists():
            return load(final), final, True
        with open(final.parent / f"{key}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # wait for any concurrent producer
            if (final / "_complete").exists():
                return load(final), final, True
            log.info("cache miss: %s/%s, producing", name, key)
            value = produce()
            tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=final.parent))
            try:
                save(value, tmp)
                (tmp / "settings.json").write_text(
                    json.dumps(_jsonable(settings), indent=2, sort_keys=True)
                )
                (tmp / "_complete").touch()
                if final.exists():  # a stale, incomplete entry
                    shutil.rmtree(final)
                os.replace(tmp, final)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        return value, final, False
