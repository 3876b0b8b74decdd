"""The system C compiler, one way to call it and one way to keep what it builds.

Three parts of pimpcs build C: the compiled training step (:mod:`pimpcs.learn.compiled`, cached
across processes in the artifact cache), the simulator's compiled plant
(:mod:`pimpcs.simulation.simulate`, built once per process) and the C controller export
(:mod:`pimpcs.deploy.c_export`: loaded into Python to test it against the other runtimes, and timed
in a C loop; a firmware build compiles ``controller.c`` with its own toolchain instead).
"""

from __future__ import annotations

import atexit
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

from pimpcs.util.cache import ArtifactCache

# a shared library for ctypes or CasADi's external: the C export's and the plant's flags
SHARED_FLAGS = ("-std=c99", "-O2", "-shared", "-fPIC")
STDERR_TAIL = 4000  # characters of the compiler's messages kept in the error


def c_compiler() -> str:
    """``$CC``, else ``cc`` or ``gcc`` on the PATH."""
    env = os.environ.get("CC")
    if env:
        if not shutil.which(env.split()[0]):
            raise RuntimeError(f"$CC={env!r} is not an executable on the PATH")
        return env
    cc = shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise RuntimeError("no C compiler found: install gcc or set $CC")
    return cc


def compiler_version() -> str:
    """The first line of ``$CC --version`` (the compiler's path if it prints nothing)."""
    cc = c_compiler()
    out = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
    return out.splitlines()[0] if out else cc


@lru_cache(maxsize=1)
def cpu_id() -> str:
    """The machine and its CPU's model and feature flags (Linux), hashed: what a library built
    with ``-march=native`` depends on besides its source and compiler."""
    info = platform.machine()
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        info += "".join(sorted({ln for ln in lines if ln.startswith(("model name", "flags"))}))
    except OSError:
        info += platform.processor()
    return hashlib.sha256(info.encode()).hexdigest()[:16]


_DIRS: dict[str, Path] = {}


def process_dir(prefix: str) -> Path:
    """This process's build directory for ``prefix`` (made once, removed at exit)."""
    if prefix not in _DIRS:
        _DIRS[prefix] = Path(tempfile.mkdtemp(prefix=prefix))
        atexit.register(shutil.rmtree, _DIRS[prefix], True)
    return _DIRS[prefix]


def build(
    sources: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    flags: Sequence[str] = SHARED_FLAGS,
) -> Path:
    """``$CC flags sources -o out -lm``; a RuntimeError with the command and the compiler's
    messages if it fails."""
    out = Path(out)
    cmd = [c_compiler(), *flags, *(str(s) for s in sources), "-o", str(out), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stderr[-STDERR_TAIL:]}")
    return out


def compile_c(
    c_file: str | os.PathLike[str],
    out_so: str | os.PathLike[str],
    extra_flags: Sequence[str] = (),
) -> Path:
    """Build ``c_file`` into a shared library (``-std=c99 -O2 -shared -fPIC``, then
    ``extra_flags``): the C controller export, the simulator's compiled plant."""
    return build([c_file], out_so, (*SHARED_FLAGS, *extra_flags))


def cached_library(
    src: str,
    name: str,
    flags: Sequence[str],
    *,
    cache_root: str | None,
    group: str,
    key: Mapping[str, Any] | None = None,
) -> Path:
    """The shared library built from the C source ``src`` with ``flags``: kept in the artifact
    cache under ``cache_root/<group>/`` (keyed by the source's sha256, the compiler's version,
    the flags and ``key``; ``<name>.so`` and ``<name>.c``, verified by the cache's manifest on
    load) or, with no ``cache_root``, built once into this process's directory for ``group``."""
    full = {
        "source_sha256": hashlib.sha256(src.encode()).hexdigest(),
        "compiler": compiler_version(),
        "flags": list(flags),
        **(key or {}),
    }
    if cache_root is None:
        out = process_dir(f"pimpcs-{group}-") / f"{name}_{full['source_sha256'][:16]}.so"
        if not out.exists():
            c = out.with_suffix(".c")
            c.write_text(src)
            build([c], out, flags)
        return out

    def produce() -> bytes:
        with tempfile.TemporaryDirectory(prefix=f"pimpcs-{group}-") as d:
            c = Path(d) / f"{name}.c"
            c.write_text(src)
            return build([c], Path(d) / f"{name}.so", flags).read_bytes()

    def save(blob: bytes, entry: Path) -> None:
        (entry / f"{name}.so").write_bytes(blob)
        (entry / f"{name}.c").write_text(src)

    def load(entry: Path) -> bytes:
        return (entry / f"{name}.so").read_bytes()

    # on a miss the value is the produced bytes: the entry's file is what is loaded either way
    _, entry, _ = ArtifactCache(cache_root).get_or_create(group, full, produce, save, load)
    return entry / f"{name}.so"
