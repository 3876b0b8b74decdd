"""The system C compiler: for the C controller export and for compiled CasADi functions."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path


def c_compiler() -> str:
    """``$CC``, else ``cc`` or ``gcc`` on the PATH."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise RuntimeError("no C compiler found: install gcc or set $CC")
    return cc


def compile_c(
    c_file: str | os.PathLike[str],
    out_so: str | os.PathLike[str],
    extra_flags: Sequence[str] = (),
) -> Path:
    """Build ``c_file`` into a shared library with the system compiler (``-O2 -shared -fPIC``).

    For loading the C export into Python (``pimpcs.deploy.export.load_c_controller``) to test
    it against the other runtimes, and for the simulator's compiled plant; a firmware build
    compiles ``controller.c`` with its own toolchain instead.
    """
    c_file, out_so = Path(c_file), Path(out_so)
    cmd = [c_compiler(), "-std=c99", "-O2", "-shared", "-fPIC", *extra_flags, str(c_file)]
    cmd += ["-o", str(out_so), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stderr}")
    return out_so
