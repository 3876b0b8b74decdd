"""A small command with and without :mod:`pimpcs.util.heap` (start-up's objects frozen out of
the cyclic collector's scans, the exit's scan skipped).

    python benchmarks/bench_startup.py [--repeats 3]

Runs ``python -m pimpcs`` on tests/cli.py's tiny settings (a warm cache: D, P and the MPC
references loaded, so the run is start-up, a few epochs, evaluation and logging) against the
same command body without either half (``python -c "...; from pimpcs.cli.main import main;
main()"``, the exit freeze marked as done), alternating the two ``--repeats`` times; and a
refused config (exit 2: imports and the check only) the same way. Prints JSON: each arm's
wall-clock and CPU seconds (children's user + system), their medians and the ratios. Both arms
on one machine, in one run, interleaved: compare within a run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.cli import TINY  # noqa: E402

ARMS = {
    "with_heap": [sys.executable, "-m", "pimpcs"],
    # the command's body without the heap's settings: the exit freeze marked as registered
    # (the body asks for it: pimpcs.cli.guarded), so nothing registers it
    "without": [
        sys.executable,
        "-c",
        "from pimpcs.util import heap; heap._at_exit.append(True); "
        "from pimpcs.cli.main import main; main()",
    ],
}


def timed(cmd: list[str], cwd: Path, ok: int) -> tuple[float, float]:
    env = dict(os.environ, PIMPCS_PROGRESS="0", PYTHONWARNINGS="ignore")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != ok:
        raise SystemExit(f"{cmd[:3]} exited {p.returncode}, not {ok}:\n{p.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    out: dict = {"repeats": args.repeats, "python": sys.version.split()[0]}
    with tempfile.TemporaryDirectory() as w:
        work = Path(w)
        run = [*TINY, f"cache_dir={work / 'cache'}"]
        timed(ARMS["with_heap"] + run, work, 0)  # fills the cache: not timed
        cases = {"tiny_run": (run, 0), "refused_config": (["train.epochs=0"], 2)}
        for case, (extra, ok) in cases.items():
            got: dict[str, dict[str, list[float]]] = {a: {"wall_s": [], "cpu_s": []} for a in ARMS}
            for _ in range(args.repeats):
                for arm, cmd in ARMS.items():
                    wall, cpu = timed(cmd + extra, work, ok)
                    got[arm]["wall_s"].append(round(wall, 3))
                    got[arm]["cpu_s"].append(round(cpu, 3))
            med = {a: {k: statistics.median(v) for k, v in got[a].items()} for a in ARMS}
            out[case] = {
                "runs": got,
                "median": med,
                "wall_ratio_without_over_with": round(
                    med["without"]["wall_s"] / med["with_heap"]["wall_s"], 3
                ),
                "cpu_ratio_without_over_with": round(
                    med["without"]["cpu_s"] / med["with_heap"]["cpu_s"], 3
                ),
            }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
