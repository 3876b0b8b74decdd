"""Signals end a run, never strand it: SIGINT/SIGTERM become :class:`Interrupted`, workers die.

Why: SIGTERM (``timeout``, ``kill``, Slurm, ``docker stop``) kills Python without unwinding, so
an MLflow run stayed RUNNING forever; CasADi turns a KeyboardInterrupt inside a solve into a
``RuntimeError``/``SystemError``, so Ctrl-C looked like a failure; loky workers do not notice
their parent's death and kept solving (then idled 300 s). Here:

- :func:`interruptible` (around one run, in the main thread) installs a handler for SIGINT and
  SIGTERM that records the signal and raises :class:`Interrupted` (a ``BaseException``, so no
  ``except Exception`` swallows it). Any exception that escapes after a signal was recorded is
  re-raised as ``Interrupted`` of that signal, whatever CasADi turned it into. On the way out it
  kills the pool's workers.
- :func:`shielded` holds signals back while a run is being created or ended (recorded, raised by
  :func:`check` or at the end of :func:`interruptible`), so that bookkeeping is never cut short;
  a signal that lands inside a database call (SQLAlchemy, MLflow's store) is held back the same
  way and re-delivered every 20 ms until the main thread is out of it.
- loky workers started inside :func:`interruptible` (or :func:`worker_watchdog`) run
  :func:`worker_init`: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` on Linux plus a thread polling
  ``os.getppid()``, so they exit when the parent dies, even by SIGKILL.
"""

from __future__ import annotations

import _thread
import contextlib
import ctypes
import logging
import os
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import FrameType
from typing import Any, TypeVar

from pimpcs.util.heap import skip_final_collection

log = logging.getLogger(__name__)

SIGNALS = (signal.SIGINT, signal.SIGTERM)
POLL_S = 0.5  # how often a worker looks for its parent


T = TypeVar("T")


class Interrupted(BaseException):
    """A run stopped by a signal; the process should exit with :attr:`exit_code`."""

    def __init__(self, signum: int, detail: str | None = None) -> None:
        super().__init__(signum)
        self.signum = int(signum)
        self.detail = detail

    @property
    def name(self) -> str:
        return signal_name(self.signum)

    @property
    def exit_code(self) -> int:
        """``128 + signum``: 130 for SIGINT, 143 for SIGTERM (what shells report)."""
        return 128 + self.signum

    def __str__(self) -> str:
        return f"interrupted by {self.name}" + (f" ({self.detail})" if self.detail else "")


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


@dataclass
class _State:
    active: bool = False  # inside interruptible(): our handler is installed
    received: int | None = None  # the first signal of this interruptible()
    pending: int | None = None  # a signal held back (shielded, or in a database call)
    shield: int = 0  # nesting depth of shielded()
    redeliveries: int = 0  # held-back signals re-sent to the main thread, not yet handled
    raised: bool = False  # the handler raised Interrupted (it may be swallowed by C code)
    detail: str | None = None  # why, when we signalled ourselves (the launcher died)


_state = _State()
_lock = threading.Lock()  # between the re-delivery timer and leaving interruptible()
last_signal: int | None = None  # the last signal handled in this process, for exit hooks

# Code that must not be cut in the middle: an exception raised inside a SQLAlchemy/sqlite call
# leaves its connection holding SQLite's write lock while the exception unwinds, so ending the
# run then fails with "database is locked" (measured: 4 runs of 10 left RUNNING).
CRITICAL = ("sqlalchemy.", "sqlite3", "mlflow.store.", "alembic.")
REDELIVER_S = 0.02


def _in_critical(frame: FrameType | None) -> bool:
    while frame is not None:
        if str(frame.f_globals.get("__name__", "")).startswith(CRITICAL):
            return True
        frame = frame.f_back
    return False


def _redeliver(signum: int) -> None:
    """Timer thread: hand a held-back signal to the main thread again (soon outside the call)."""
    with _lock:
        if _state.active and _state.pending is not None:
            _state.redeliveries += 1
            _thread.interrupt_main(signum)


def _handler(signum: int, frame: FrameType | None) -> None:
    global last_signal
    last_signal = signum
    redelivered = _state.redeliveries > 0
    if redelivered:
        _state.redeliveries -= 1
        if _state.pending is None:  # raised meanwhile by check()
            return
    if _state.received is None:
        _state.received = signum
    if _state.shield or _in_critical(frame):
        if _state.pending is None:
            log.warning(
                "%s received: held back until the current step is done", signal_name(signum)
            )
        _state.pending = _state.pending or signum
        if not _state.shield:
            t = threading.Timer(REDELIVER_S, _redeliver, args=(signum,))
            t.daemon = True
            t.start()
        return
    _state.pending = None
    _state.raised = True
    raise Interrupted(_state.received, _state.detail)


def received() -> int | None:
    """The signal that arrived during the current :func:`interruptible`, if any."""
    return _state.received


def signal_of(exc: BaseException) -> int | None:
    """The signal behind ``exc``: its own for :class:`Interrupted` and KeyboardInterrupt, else the
    one recorded (an exception escaping after a signal is that signal, e.g. CasADi's)."""
    if isinstance(exc, Interrupted):
        return exc.signum
    if isinstance(exc, KeyboardInterrupt):
        return int(signal.SIGINT)
    return _state.received


def stopping_signal(exc: BaseException | None) -> int | None:
    """The signal that ``exc`` (an exception unwinding a sweep) stands for: :class:`Interrupted`,
    KeyboardInterrupt, or ``SystemExit`` with 130/143 (a run or handler that exited for one)."""
    if exc is None:
        return None
    if isinstance(exc, Interrupted | KeyboardInterrupt):
        return signal_of(exc)
    if isinstance(exc, SystemExit) and isinstance(exc.code, int):
        signum = exc.code - 128
        return signum if signum in SIGNALS else None
    return None


@contextlib.contextmanager
def shielded() -> Iterator[None]:
    """Signals inside are recorded but not raised (see :func:`check`): for creating and ending a
    run, which must not be cut in half."""
    _state.shield += 1
    try:
        yield
    finally:
        _state.shield -= 1


def check_swallowed() -> None:
    """Raise again a signal whose :class:`Interrupted` was swallowed on its way up.

    CasADi checks for Ctrl-C inside a solve; the handler raises there, and the solver can turn
    the exception into a failed status instead of passing it on, so the run would go on as if
    nothing happened. Code that calls such a library (the MPC after every solve) calls this:
    reached in normal flow after the handler raised, the exception was lost.
    """
    if _state.active and _state.raised and _state.received is not None and not _state.shield:
        raise Interrupted(_state.received, _state.detail)


def check() -> None:
    """Raise the signal held back (by :func:`shielded` or a database call), if any (once)."""
    if _state.pending is not None and not _state.shield:
        signum, _state.pending = _state.pending, None
        raise Interrupted(signum, _state.detail)


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """SIGINT/SIGTERM raise :class:`Interrupted` inside; workers die with this process.

    Only in the main thread (Python delivers signals there) and not nested; elsewhere it does
    nothing. The previous handlers are restored on the way out.
    """
    if threading.current_thread() is not threading.main_thread() or _state.active:
        yield
        return
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    _state.active, _state.received, _state.pending, _state.shield = True, None, None, 0
    _state.redeliveries, _state.detail, _state.raised = 0, None, False
    try:
        for s in SIGNALS:
            signal.signal(s, _handler)
        _watch_own_parent_if_worker()
        with worker_watchdog():
            yield
        check()  # a signal held back at the very end still ends the process
    except BaseException as e:
        signum = signal_of(e)
        if signum is None:
            raise
        with shielded():
            stop_workers()
        if isinstance(e, Interrupted):
            raise
        raise Interrupted(signum, _state.detail) from e
    finally:
        _state.shield += 1  # a signal while restoring is recorded (last_signal), not raised
        with _lock:  # no re-delivery after this
            _state.active = False
        for s, h in previous.items():
            signal.signal(s, h)
        _state.received, _state.pending, _state.shield, _state.redeliveries = None, None, 0, 0
        _state.detail, _state.raised = None, False


_ABANDONED: list[threading.Thread] = []


def exit_now_if_abandoned(code: int) -> None:
    """Exit with ``code`` at once if a call was interrupted in its thread (the Lyapunov fit).

    Interpreter finalization after interrupting the solver's thread crashed: SIGSEGV while
    the thread was still inside the solver, and glibc's "FATAL: exception not rethrown" abort
    after it had ended (native solver threads unwinding at exit). The run is already closed
    by then, so flush and leave without finalizing. Single runs only: a sweep's parent in the
    same process needs its atexit hooks.
    """
    if _ABANDONED:
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def call_interruptibly(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a daemon thread while the main thread waits in short slices.

    Python runs signal handlers in the main thread between bytecodes only, so a long C call
    (the Clarabel solve of the Lyapunov fit) would hold a SIGINT/SIGTERM back until it returns;
    waiting here instead lets the handler raise at once. The abandoned thread dies with the
    process.
    """
    out: dict[str, Any] = {}

    def work() -> None:
        try:
            out["value"] = fn(*args)
        except BaseException as e:  # handed to the caller below
            out["error"] = e

    t = threading.Thread(target=work, daemon=True, name=f"pimpcs-{getattr(fn, '__name__', 'call')}")
    t.start()
    try:
        while t.is_alive():
            t.join(0.05)
    except BaseException:
        _ABANDONED.append(t)  # still inside C code: the process must not finalize around it
        raise
    if "error" in out:
        raise out["error"]
    return out["value"]


def stop_workers() -> None:
    """Kill the workers of joblib's reusable loky pool, if one exists (idle ones included)."""
    try:
        # joblib is imported where used: importing this module does not load it
        # (docs/development.md, Imports)
        from joblib.externals.loky import reusable_executor
    except ImportError:  # pragma: no cover - joblib without loky
        return
    ex = getattr(reusable_executor, "_executor", None)
    if ex is None:
        return
    try:
        ex.shutdown(wait=True, kill_workers=True)
    except Exception as e:  # an already broken pool: its workers are gone or going
        log.debug("stopping the worker pool: %s", e)


def install_exit_handlers() -> dict[int, object]:
    """For a process that coordinates (a sweep's launcher): SIGINT/SIGTERM raise ``SystemExit``
    (128 + signum), so ``atexit`` hooks run (they do not on a default SIGTERM) and joblib kills
    its workers while unwinding. Returns the previous handlers (main thread only, else ``{}``)."""
    if threading.current_thread() is not threading.main_thread():
        return {}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        global last_signal
        last_signal = signum
        if _in_critical(frame):  # not inside a database call: re-delivered right after it
            t = threading.Timer(REDELIVER_S, _thread.interrupt_main, args=(signum,))
            t.daemon = True
            t.start()
            return
        raise SystemExit(128 + signum)

    return {s: signal.signal(s, on_signal) for s in SIGNALS}


def restore_handlers(previous: dict[int, object]) -> None:
    if threading.current_thread() is threading.main_thread():
        for s, h in previous.items():
            signal.signal(s, h)  # type: ignore[arg-type]


# ---- workers --------------------------------------------------------------------------------


@contextlib.contextmanager
def worker_watchdog() -> Iterator[None]:
    """loky workers that joblib starts inside run :func:`worker_init` (they die with us).

    Done through ``joblib.parallel_config`` so that every ``Parallel`` of the pipeline gets it
    without an argument; only where joblib would use loky processes anyway (at the top level:
    inside a Hydra joblib job joblib nests with threads and is left as it is).
    """
    try:
        from joblib import parallel_config
        from joblib._parallel_backends import LokyBackend
        from joblib.parallel import get_active_backend
    except ImportError:  # pragma: no cover - another joblib layout: no hook, same behaviour
        yield
        return
    backend, _ = get_active_backend()
    if type(backend) is not LokyBackend or (backend.nesting_level or 0) > 0:
        yield
        return
    with parallel_config(backend="loky", initializer=worker_init, initargs=(os.getpid(),)):
        yield


def worker_init(parent_pid: int) -> None:
    """Runs first in each loky worker: exit as soon as ``parent_pid`` is gone; ignore SIGINT.

    Ctrl-C reaches the whole process group; the parent decides and kills the workers, so a worker
    does not print its own KeyboardInterrupt traceback.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    skip_final_collection()  # the worker's exit, not a scan of its imports (pimpcs.util.heap)
    _die_with_parent()
    if os.getppid() != parent_pid:  # died before prctl took effect
        os._exit(1)
    threading.Thread(
        target=_watch_parent, args=(parent_pid, None), daemon=True, name="pimpcs-parent-watch"
    ).start()


def _die_with_parent() -> None:
    """Linux: the kernel sends SIGKILL when the parent exits (prctl PR_SET_PDEATHSIG)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) != 0:  # 1 = PR_SET_PDEATHSIG
            log.debug("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
    except (OSError, AttributeError):  # no libc.prctl: the polling thread still works
        pass


def _watch_parent(parent_pid: int, grace_s: float | None) -> None:
    """Poll ``os.getppid()``; once the parent is gone: without ``grace_s`` exit at once, with it
    interrupt the main thread (SIGTERM: the run ends KILLED) and exit after at most ``grace_s``."""
    while os.getppid() == parent_pid:
        time.sleep(POLL_S)
    if grace_s is not None and _state.active:
        _state.detail = f"parent process {parent_pid} is gone"
        _thread.interrupt_main(signal.SIGTERM)
        t_end = time.monotonic() + grace_s
        while _state.active and time.monotonic() < t_end:
            time.sleep(0.1)
    os._exit(128 + int(signal.SIGTERM))


_own_watch: threading.Thread | None = None


def _watch_own_parent_if_worker() -> None:
    """A run inside a loky worker (a Hydra joblib launcher job) ends when the launcher dies.

    Without it a SIGKILLed sweep left its jobs running to the end and idling 300 s after.
    """
    global _own_watch
    if _own_watch is not None:
        return
    try:
        from joblib.externals.loky import process_executor
    except ImportError:  # pragma: no cover
        return
    if getattr(process_executor, "_CURRENT_DEPTH", 0) < 1:
        return  # a top-level command: its parent is a shell, which may go (nohup) legitimately
    _own_watch = threading.Thread(
        target=_watch_parent, args=(os.getppid(), 10.0), daemon=True, name="pimpcs-parent-watch"
    )
    _own_watch.start()


def crash_report(prog: str, exc: BaseException, inputs: str, log_dir: str | None = None) -> int:
    """An unexpected exception as one line on stderr (the command, the error, its input and
    where the traceback is) and the traceback in ``<log_dir>/<prog>-error.log`` (a new file in
    the temporary directory without one); returns the exit code 1."""
    text = "".join(traceback.format_exception(exc))
    name = prog.replace(" ", "-").replace("python -m ", "")
    try:
        if log_dir is None:
            raise OSError
        path = os.path.join(log_dir, f"{name}-error.log")
        with open(path, "a") as fh:
            fh.write(text)
    except OSError:
        fd, path = tempfile.mkstemp(prefix=f"{name}-error-", suffix=".log")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
    first = str(exc).splitlines()[0] if str(exc) else ""
    print(
        f"{prog}: unexpected error: {type(exc).__name__}: {first} "
        f"(input: {inputs or 'the defaults'}; the traceback is in {path}; please report it)",
        file=sys.stderr,
    )
    return 1


def command(prog: str, body: Callable[[], int], inputs: str = "") -> int:
    """Run a short command's ``body`` so that SIGINT / SIGTERM end it with 130 / 143 and one
    line on stderr, never a traceback (what :func:`interruptible` does for the long ones); an
    unexpected exception is :func:`crash_report`'s one line and exit 1."""
    try:
        with interruptible():
            return body()
    except Interrupted as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return e.exit_code
    except Exception as e:
        return crash_report(prog, e, inputs or " ".join(sys.argv[1:]))
