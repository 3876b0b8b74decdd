"""The cyclic garbage collector of a pimpcs command: start-up's objects kept out of its work.

A command's imports (torch, Hydra, CasADi, cvxpy; MLflow and TorchDynamo later in a run) make
some 600,000 objects that live as long as the process. CPython's cyclic collector rescans every
one of them at each full collection (nine during a small run's start-up) and once more when the
interpreter exits: about 2.5 s of an 11.5 s tiny run (``tests/cli.py``'s ``TINY``), spent
finding that modules and classes are still alive. The standard library's answer is
:func:`gc.freeze`: it moves the objects the collector tracks into a permanent generation that
no collection visits.

- :func:`imports_kept` wraps a command's imports: no collection while they run, everything they
  made frozen after (a frozen object is never freed by the cyclic collector; start-up's objects
  would not have been: they are referenced by modules); and the collection at exit skipped.
- :func:`skip_final_collection` is the exit half alone, for processes whose imports are not in
  our hands (loky's and Hydra's joblib workers, which import a job's modules when they unpickle
  it).

Nothing else changes: reference counting frees every acyclic object as before, objects made
after the freeze are collected as before, and the exit handlers (MLflow's, loky's, logging's)
all run; the frozen collection at exit only skips proving that everything is garbage when the
process is about to return its memory anyway. Library code never calls these: only the commands
and the workers they start.
"""

from __future__ import annotations

import atexit
import contextlib
import gc
from collections.abc import Iterator

_at_exit: list[bool] = []  # the exit freeze registered in this process


def skip_final_collection() -> None:
    """At exit, freeze what is left before the interpreter's last full collection (once per
    process; registered as an exit handler, so the handlers registered before it run after it:
    what they make is still collected)."""
    if not _at_exit:
        atexit.register(gc.freeze)
        _at_exit.append(True)


@contextlib.contextmanager
def imports_kept() -> Iterator[None]:
    """Around a command's imports: the collector paused while they run, their objects frozen
    after, and the collection at exit skipped."""
    skip_final_collection()
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if was_enabled:
            gc.enable()
