"""Expert benchmark: per-solver solve times, full dataset wall time (cold and cached).

    python benchmarks/bench_expert.py [--n-jobs 2] [--solver-trajs 4]

Prints median / p95 ms per warm-started solve for each NLP solver on the same closed-loop
landings, then generates the paper's 273-trajectory grid dataset into a fresh cache with the
default solver, loads it back from the cache, and reports landings, landing time range and the
minimum height in D. Timings are wall-clock on this machine: compare within one run.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from pimpcs.expert import MPCSettings
from pimpcs.expert.data import Dataset, InitialStateSet, expert_rollouts, generate_rollouts
from pimpcs.expert.mpc import SOLVERS
from pimpcs.simulation.metrics import first_entry_time, safes, successes
from pimpcs.simulation.simulate import SimSettings
from pimpcs.systems.planar_quadrotor import QuadrotorParams
from pimpcs.util.cache import ArtifactCache


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n-jobs", type=int, default=2)
    ap.add_argument("--solver-trajs", type=int, default=4)
    ap.add_argument("--skip-full", action="store_true")
    a = ap.parse_args()
    p, sim = QuadrotorParams(), SimSettings()
    grid = InitialStateSet().states()
    pick = grid[np.linspace(0, len(grid) - 1, a.solver_trajs).astype(int)]

    print(f"== solve time per solver ({len(pick)} landings x {sim.steps} warm-started solves)")
    print(
        f"{'solver':<10} {'median ms':>10} {'p95 ms':>8} {'max ms':>8} {'failed':>7} {'iters':>6}"
    )
    for name in SOLVERS:
        r = generate_rollouts(p, MPCSettings(solver=name, fallback=None), sim, pick, n_jobs=1)
        ms = r.solve_ms.ravel()
        print(
            f"{name:<10} {np.median(ms):10.3f} {np.percentile(ms, 95):8.3f} {ms.max():8.2f} "
            f"{int((~r.solve_ok).sum()):7d} {np.mean(r.iterations):6.2f}"
        )
    if a.skip_full:
        return
    with tempfile.TemporaryDirectory() as tmp:
        cache = ArtifactCache(tmp)
        t0 = time.perf_counter()
        r, _, hit = expert_rollouts(cache, p, MPCSettings(), sim, grid, n_jobs=a.n_jobs)
        cold = time.perf_counter() - t0
        assert not hit
        t0 = time.perf_counter()
        r2, _, hit = expert_rollouts(cache, p, MPCSettings(), sim, grid, n_jobs=a.n_jobs)
        d = Dataset.from_rollouts(r2)
        warm = time.perf_counter() - t0
        assert hit and np.array_equal(r.states, r2.states)
    ok = successes(r.states, p)
    t_land = first_entry_time(r.states, p.dt_c, p)
    print(f"== full dataset: {len(grid)} trajectories x {sim.steps} = {len(d)} tuples")
    print(f"generation with {a.n_jobs} workers (cold cache): {cold:.1f} s")
    print(f"load from cache:                    {warm:.2f} s")
    print(f"expert landings: {int(ok.sum())}/{len(grid)}; safe: {int(safes(r.states, p).sum())}")
    print(f"first entry into the landing region: {np.nanmin(t_land):.2f}-{np.nanmax(t_land):.2f} s")
    print(
        f"minimum y in D: {d.s_plus[:, 1].min():.4f} m; final y: "
        f"{r.states[:, -1, 1].min():.3f}-{r.states[:, -1, 1].max():.3f} m"
    )
    print(
        f"failed solves: {int((~r.solve_ok).sum())}, fallbacks: {int(r.fallback.sum())}, "
        f"trajectories flagged: {len(r.failed_trajectories)}"
    )
    ms = r.solve_ms.ravel()
    print(
        f"default solver in the full run: median {np.median(ms):.3f} ms, p95 "
        f"{np.percentile(ms, 95):.3f} ms"
    )


if __name__ == "__main__":
    main()
