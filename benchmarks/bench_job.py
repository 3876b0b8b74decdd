"""Where a job's time goes, this tree against an earlier revision, in one run (prints JSON).

    python benchmarks/bench_job.py [--baseline REV] [--cache-dir DIR] [--repeats 2] [-- ARGS]

Runs the same warm job (default: the tiny study's job, No. 7, seed 0, 10 epochs, the full data
and scenario suite, tracked in a fresh SQLite store) with ``python -m cProfile`` in this tree
and in a ``git worktree`` of ``--baseline`` (a revision; default ``HEAD``: the last commit),
alternating so both see the same machine load, after one untimed run each that fills the
cache. Reports each job's wall time and the cumulative seconds of its stages, found by
function name in the profile (a stage a revision does not have is omitted):

- ``imports_and_config``: the process before the job's function runs (imports, Hydra);
- ``data_and_P``: D and P from the cache; ``train``; ``evaluate`` and inside it
  ``draw_splits`` (episodes, OOD hull test), ``references`` (MPC and baselines from the
  cache), ``scenario_benchmark`` (the surrogate on both splits), ``timing_runs`` (surrogate
  vs MPC closed-loop timing), ``runtime_latency`` (every export's latency);
- ``exports`` (TorchScript, ONNX, C), ``plots``, and ``mlflow`` (the tracked run less the
  pipeline, exports and plots: parameters, metrics, artifacts, model, dataset).
Profiling inflates Python-heavy stages; compare the two revisions, not absolute seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
JOB = ["seed=0", "train.epochs=10"]
# stage -> (file suffix, function name) alternatives; the first found is taken
STAGES = {
    # (the experiments/ paths: a baseline from before the split by role)
    "job": [("cli/main.py", "main"), ("experiments/app.py", "main")],
    "tracked_run": [("runs/tracked.py", "run_tracked"), ("experiments/app.py", "run_tracked")],
    "pipeline": [("runs/pipeline.py", "run"), ("experiments/pipeline.py", "run")],
    "data_and_P": [("runs/pipeline.py", "prepare"), ("experiments/pipeline.py", "prepare")],
    "load_data": [("runs/pipeline.py", "load_data"), ("experiments/pipeline.py", "load_data")],
    "lyapunov_profile": [
        ("runs/pipeline.py", "lyapunov_profile"),
        ("experiments/pipeline.py", "lyapunov_profile"),
    ],
    "train": [("learn/train.py", "train"), ("learn/train.py", "train_ensemble")],
    "evaluate": [("evaluation/evaluate.py", "evaluate")],
    "draw_splits": [("simulation/scenarios.py", "draw_splits")],
    "references": [("evaluation/evaluate.py", "mpc_references")],
    "scenario_benchmark": [("evaluation/benchmark.py", "benchmark_policy")],
    "timing_runs": [("evaluation/evaluate.py", "time_controllers")],
    "runtime_latency": [("evaluation/evaluate.py", "runtime_metrics")],
    "exports": [("deploy/export.py", "export_all")],
    "plots": [("evaluation/evaluate.py", "plot_case")],
}


def stages(prof: Path) -> dict[str, float]:
    st = pstats.Stats(str(prof))
    total = max(v[3] for v in st.stats.values())
    found: dict[str, float] = {}
    for name, alts in STAGES.items():
        for suffix, fn in alts:
            t = sum(v[3] for (f, _, n), v in st.stats.items() if n == fn and f.endswith(suffix))
            if t:
                found[name] = found.get(name, 0.0) + t
    out = {"profiled_total": total}
    if "job" in found:
        out["imports_and_config"] = total - found["job"]
    if "data_and_P" not in found and "load_data" in found:
        found["data_and_P"] = found["load_data"] + found.get("lyapunov_profile", 0.0)
    for k in STAGES:
        if k in ("job", "tracked_run", "pipeline", "load_data", "lyapunov_profile"):
            continue
        if k in found:
            out[k] = found[k]
    if "tracked_run" in found and "pipeline" in found:
        rest = found["tracked_run"] - found["pipeline"]
        out["mlflow"] = rest - found.get("exports", 0.0) - found.get("plots", 0.0)
    return {k: round(v, 2) for k, v in out.items()}


def job(tree: Path, args: list[str], work: Path, prof: Path | None) -> float:
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PIMPCS_PROGRESS="0", PYTHONWARNINGS="ignore", PYTHONPATH=str(tree))
    cmd = [sys.executable, *(["-m", "cProfile", "-o", str(prof)] if prof else []), "-m", "pimpcs"]
    t0 = time.perf_counter()
    r = subprocess.run([*cmd, *args], cwd=work, env=env, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"job in {tree} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline", default="HEAD", help="the revision to compare with")
    ap.add_argument("--cache-dir", default=".cache/pimpcs")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("args", nargs="*", help="overrides of the job (after --)")
    a = ap.parse_args()
    args = [*JOB, *a.args, f"cache_dir={Path(a.cache_dir).resolve()}"]
    res: dict = {"args": args, "baseline": a.baseline}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base),
                        a.baseline], check=True, capture_output=True)  # fmt: skip
        try:
            trees = {"baseline": base, "this": ROOT}
            for name, tree in trees.items():  # fill the cache (the baseline may key D anew)
                job(tree, args, Path(tmp) / f"warm_{name}", None)
            runs: dict[str, list] = {k: [] for k in trees}
            for i in range(a.repeats):
                for name, tree in trees.items():
                    prof = Path(tmp) / f"{name}{i}.prof"
                    wall = job(tree, args, Path(tmp) / f"{name}{i}", prof)
                    runs[name].append({"wall_s": round(wall, 1), **stages(prof)})
            for name, rs in runs.items():
                best = min(rs, key=lambda r: r["wall_s"])
                res[name] = {"wall_s": [r["wall_s"] for r in rs], "stages_of_fastest": best}
            res["wall_ratio"] = round(
                min(res["baseline"]["wall_s"]) / min(res["this"]["wall_s"]), 2
            )
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)],
                           capture_output=True)  # fmt: skip
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
