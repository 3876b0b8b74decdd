"""The C controller's latency on a real-time target: the controller called from a C loop
(``c/latency_main.c``), without Python's call overhead."""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

from pimpcs.deploy.c_source import C_NAME, c_template, macro_prefix
from pimpcs.util.ccompile import build


def c_loop_latency(c_file: str | os.PathLike[str], n_calls: int, name: str = C_NAME) -> float:
    """Nanoseconds per call of the C controller called ``n_calls`` times from a C loop.

    The latency the controller has on a real-time target, without Python's call overhead:
    each input depends on the previous output, the outputs go to a ``volatile`` sink, and
    the time is taken with ``clock_gettime(CLOCK_MONOTONIC)`` inside the program (after 1000
    warm-up calls). Built with ``-O2``, the controller in its own translation unit.
    """
    if n_calls < 1:
        raise ValueError(f"n_calls must be >= 1, got {n_calls}")
    c_file = Path(c_file).resolve()
    with tempfile.TemporaryDirectory() as tmp:
        main_c, exe = Path(tmp) / "bench_main.c", Path(tmp) / "bench"
        harness = c_template("latency_main.c").substitute(P=macro_prefix(name), name=name)
        main_c.write_text(harness)
        build([main_c, c_file], exe, ("-std=c99", "-O2", "-I", str(c_file.parent)))
        r = subprocess.run([str(exe), str(n_calls)], capture_output=True, text=True, check=True)
        return float(r.stdout.strip())


__all__ = ["c_loop_latency"]
