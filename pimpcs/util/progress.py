"""Progress bars for long steps (stderr; quiet when PIMPCS_PROGRESS=0)."""

from __future__ import annotations

import os
import sys
from typing import Any

from tqdm.auto import tqdm


def progress(disable: bool = False, **kwargs: Any) -> tqdm:
    disable = disable or os.environ.get("PIMPCS_PROGRESS", "1") == "0"
    return tqdm(file=sys.stderr, disable=disable, mininterval=1.0, dynamic_ncols=True, **kwargs)
