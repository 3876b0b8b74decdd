"""pimpcs.util.heap: start-up's objects frozen, later ones collected, the exit's scan skipped.

Each case runs in a fresh interpreter (the module changes the process's collector); it imports
only the standard library and pimpcs.util.heap, so each takes a few hundredths of a second."""

import subprocess
import sys
import textwrap

# a reference cycle whose finalizer says when the cyclic collector frees it
CYCLE = """
import gc, os
class Cycle:
    def __init__(self, name):
        self.me, self.name = self, name
    def __del__(self):
        os.write(1, f"freed {self.name}\\n".encode())
"""


def _run(body: str) -> str:
    code = CYCLE + textwrap.dedent(body)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return p.stdout


def test_a_cycle_left_at_exit_is_freed_by_the_last_collection_without_it():
    # the expectation the module changes: CPython frees cyclic garbage at exit
    assert _run("c = Cycle('at exit'); del c") == "freed at exit\n"


def test_the_exit_scan_is_skipped_and_registered_once():
    out = _run(
        """
        import atexit
        from pimpcs.util.heap import skip_final_collection
        skip_final_collection(); skip_final_collection()
        print(atexit._ncallbacks())
        c = Cycle('at exit'); del c
        """
    )
    lines = out.splitlines()
    assert lines[0] == "1"  # one exit handler, however often it is asked for
    assert "freed at exit" not in out  # the exit's full collection had nothing to scan


def test_imports_are_frozen_and_the_collector_restored():
    out = _run(
        """
        from pimpcs.util.heap import imports_kept
        before = gc.get_freeze_count()
        with imports_kept():
            inside = gc.isenabled()
            made = [Cycle(f"start-up {i}") for i in range(1000)]  # what imports leave
            del made  # garbage now, but frozen before any collection could see it
        print(inside, gc.isenabled(), gc.get_freeze_count() - before >= 1000)
        gc.collect()  # start-up's cycles stay: frozen
        later = Cycle("later"); del later
        gc.collect()  # made after the freeze: collected as before
        print("end")
        """
    )
    assert out.splitlines() == ["False True True", "freed later", "end"]


def test_a_paused_collector_stays_paused():
    out = _run(
        """
        from pimpcs.util.heap import imports_kept
        gc.disable()
        with imports_kept():
            pass
        print(gc.isenabled())
        """
    )
    assert out == "False\n"
