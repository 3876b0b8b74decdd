"""Progress bars for long steps (stderr; quiet when PIMPCS_PROGRESS=0, or on a thread that
runs :func:`quiet`: work in the background must not scribble over the foreground's bar)."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from collections.abc import Iterator
from typing import Any

from tqdm.auto import tqdm

_local = threading.local()


def progress(disable: bool = False, **kwargs: Any) -> tqdm:
    disable = disable or os.environ.get("PIMPCS_PROGRESS", "1") == "0"
    disable = disable or getattr(_local, "quiet", False)
    return tqdm(file=sys.stderr, disable=disable, mininterval=1.0, dynamic_ncols=True, **kwargs)


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """No progress bars from this thread inside the block."""
    _local.quiet = True
    try:
        yield
    finally:
        _local.quiet = False
