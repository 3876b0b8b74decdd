"""``python -m pimpcs.ui`` from start to "Ctrl-C stops", with MLflow's server-side jobs off (the
command's default) and on (``MLFLOW_SERVER_ENABLE_JOB_EXECUTION=true``, MLflow's own default).

    python benchmarks/bench_ui_start.py [--repeats 3]

Serves an empty SQLite store on a free port, alternating the two arms ``--repeats`` times.
Prints JSON: per arm the wall-clock seconds to the "Ctrl-C stops" line, the CPU seconds of the
command and every process of the servers' sessions (read from /proc 5 s after that line), the
number of those processes, and the medians; then the ratios. Wall-clock on this machine: compare
within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.servers import free_port  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> tuple[int, int, float] | None:
    """(parent pid, session id, CPU seconds) of a live process."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(f[1]), int(f[3]), (int(f[11]) + int(f[12])) / TICK


def _tree_cpu(root: int) -> tuple[float, int]:
    """CPU seconds and count of ``root`` and of every process in a session one of its
    children leads (the servers start in sessions of their own)."""
    stats = {int(p.name): _stat(int(p.name)) for p in Path("/proc").iterdir() if p.name.isdigit()}
    stats = {k: v for k, v in stats.items() if v}
    sessions = {pid for pid, (ppid, _, _) in stats.items() if ppid == root}
    procs = [pid for pid, (_, sid, _) in stats.items() if sid in sessions or pid == root]
    return sum(stats[p][2] for p in procs), len(procs)


def one(store: Path, jobs: bool) -> dict[str, float]:
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_SERVER_ENABLE_JOB_EXECUTION"}
    if jobs:  # else the command's own default
        env["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] = "true"
    cmd = [sys.executable, "-m", "pimpcs.ui", "--tracking-uri", f"sqlite:///{store}"]
    t0 = time.perf_counter()
    ui = subprocess.Popen(
        [*cmd, "--port", str(free_port())],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
    )  # fmt: skip
    try:
        for line in ui.stdout:
            if "Ctrl-C stops" in line:
                break
        else:
            raise SystemExit(f"pimpcs.ui exited {ui.wait()} before serving")
        wall = time.perf_counter() - t0
        time.sleep(5.0)  # the job runner's consumers finish starting after the server answers
        cpu, n = _tree_cpu(ui.pid)
    finally:
        ui.send_signal(signal.SIGINT)
        ui.wait(timeout=60)
    return {"wall_s": round(wall, 2), "cpu_s": round(cpu, 2), "processes": n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    arms = {"jobs_off": False, "jobs_on": True}
    got: dict[str, list[dict[str, float]]] = {a: [] for a in arms}
    with tempfile.TemporaryDirectory() as w:
        store = Path(w) / "mlflow.db"
        import mlflow

        mlflow.MlflowClient(f"sqlite:///{store}").create_experiment("probe")
        for _ in range(args.repeats):
            for arm, jobs in arms.items():
                got[arm].append(one(store, jobs))
    med = {a: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for a, rs in got.items()}
    out = {
        "repeats": args.repeats,
        "runs": got,
        "median": med,
        "wall_ratio_on_over_off": round(med["jobs_on"]["wall_s"] / med["jobs_off"]["wall_s"], 3),
        "cpu_ratio_on_over_off": round(med["jobs_on"]["cpu_s"] / med["jobs_off"]["cpu_s"], 3),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
