"""Expert benchmark: generated vs interpreted solver, per-solver times, the dataset's wall time.

    python benchmarks/bench_expert.py [--trajs 6] [--n-jobs 2] [--skip-full]

1. ``backends``: the default expert (sqpmethod + qrqp) with the CasADi-generated C solver
   (``generated``, what ``backend=auto`` runs: qrqp's factorization reused while its active set
   is unchanged), the same generated C without that reuse (``generated_as_casadi_emits``) and
   CasADi's interpreted solver, all three solving the same stored closed-loop states (an
   interpreted landing from each start), each warm-started along its own solves, one landing
   per backend in turn with the order rotated, so that each runs as in use (one solver along a
   trajectory) and the machine's load drifts over all alike. Reports median / p95
   wall time per warm ``NMPC.solve`` (what every stage pays: D, the baselines, DAgger labels, the
   filter's fallback), the ratios of the medians to the interpreted one, the largest difference
   of the returned corrections and how often the success flags agree; plus the one-off build of
   the generated solver (C generation and compilation) and its load from the cache.
2. ``solvers``: median / p95 ms per warm-started solve of every NLP solver (interpreted) on the
   same landings.
3. ``dataset`` (unless ``--skip-full``): the paper's 273-start grid dataset into a fresh cache
   with the default expert (2 workers), cold and loaded back.

Prints one JSON object. Timings are wall-clock on this machine: compare within one run.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace

import numpy as np

from pimpcs.expert import NMPC, MPCSettings, codegen
from pimpcs.expert.data import Dataset, InitialStateSet, expert_rollouts, generate_rollouts
from pimpcs.expert.mpc import SOLVERS, _compiled, _nlp, generated_source, solver_library
from pimpcs.simulation.metrics import safes, successes
from pimpcs.simulation.simulate import SimSettings
from pimpcs.systems.planar_quadrotor import QuadrotorParams
from pimpcs.util.cache import ArtifactCache


def _round(x):
    if isinstance(x, float):
        return float(f"{x:.4g}")
    if isinstance(x, dict):
        return {k: _round(v) for k, v in x.items()}
    return x


def _ms(v: list[float]) -> dict[str, float]:
    a = np.asarray(v) * 1e3
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95))}


def backends(system, sim, starts) -> dict:
    st = MPCSettings(fallback=None)
    interp_st = replace(st, backend="interpreted")
    ref = generate_rollouts(system, interp_st, sim, starts, n_jobs=1, desc="stored states")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        _compiled.cache_clear()
        src = _compiled(system, st.for_system(system))[-1]
        gen_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        lib = solver_library(system, st, tmp)
        build_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        solver_library(system, st, tmp)
        load_s = time.perf_counter() - t0
        full = st.for_system(system)
        plain_src = generated_source(_nlp(system, full)[0], full.max_iter, False)
        plain = codegen.library(plain_src, tmp)
        mpcs = {
            "generated": NMPC(system, st, library=lib),
            "generated_as_casadi_emits": NMPC(system, st, library=str(plain)),
            "interpreted": NMPC(system, interp_st),
        }
        t: dict[str, list[float]] = {k: [] for k in mpcs}
        diff = {k: 0.0 for k in mpcs if k != "interpreted"}
        agree = {k: 0 for k in diff}
        n = 0
        names = list(mpcs)
        for i, states in enumerate(ref.states):
            out: dict[str, list] = {}
            # one landing per backend in turn, the order rotated landing by landing: each
            # backend runs as it does in use (one solver along a trajectory, its code and data
            # in the caches), and the machine's load drifts over all alike
            for k in names[i % 3 :] + names[: i % 3]:
                m = mpcs[k]
                m.reset()
                out[k] = []
                for s in states[:-1]:
                    t1 = time.perf_counter()
                    out[k].append(m.solve(s))
                    t[k].append(time.perf_counter() - t1)
            for j, (ui, si) in enumerate(out["interpreted"]):
                for k in diff:
                    diff[k] = max(diff[k], float(np.max(np.abs(out[k][j][0] - ui))))
                    agree[k] += out[k][j][1].success == si.success
                n += 1
    res = {k: _ms(v) for k, v in t.items()}
    med = res["interpreted"]["median_ms"]
    res["ratio_of_medians"] = {k: med / res[k]["median_ms"] for k in diff}
    res |= {
        "solves": n,
        "max_abs_diff_u_c": diff,
        "success_flags_agree": {k: f"{v}/{n}" for k, v in agree.items()},
        "c_source_kb": len(src) / 1e3,
        "generate_s": gen_s,
        "compile_s": build_s,
        "load_from_cache_s": load_s,
    }
    return res


def solvers(system, sim, starts) -> dict:
    out = {}
    for name in SOLVERS:
        st = MPCSettings(solver=name, fallback=None, backend="interpreted")
        r = generate_rollouts(system, st, sim, starts, n_jobs=1, desc=name)
        ms = r.solve_ms.ravel()
        out[name] = {
            "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)),
            "failed": int((~r.solve_ok).sum()),
            "mean_iterations": float(np.mean(r.iterations)),
        }
    return out


def dataset(system, sim, grid, n_jobs: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cache = ArtifactCache(tmp)
        t0 = time.perf_counter()
        r, _, hit = expert_rollouts(cache, system, MPCSettings(), sim, grid, n_jobs=n_jobs)
        cold = time.perf_counter() - t0
        assert not hit
        t0 = time.perf_counter()
        r2, _, hit = expert_rollouts(cache, system, MPCSettings(), sim, grid, n_jobs=n_jobs)
        d = Dataset.from_rollouts(r2)
        warm = time.perf_counter() - t0
        assert hit and np.array_equal(r.states, r2.states)
    ms = r.solve_ms.ravel()
    return {
        "trajectories": len(grid),
        "tuples": len(d),
        "workers": n_jobs,
        "cold_s": cold,
        "load_s": warm,
        "landings": int(successes(r.states, system).sum()),
        "safe": int(safes(r.states, system).sum()),
        "failed_solves": int((~r.solve_ok).sum()),
        "fallbacks": int(r.fallback.sum()),
        "solve_median_ms": float(np.median(ms)),
        "solve_p95_ms": float(np.percentile(ms, 95)),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n-jobs", type=int, default=2)
    ap.add_argument("--trajs", type=int, default=6)  # a multiple of 3: each order alike
    ap.add_argument("--skip-full", action="store_true")
    a = ap.parse_args()
    system, sim = QuadrotorParams(), SimSettings()
    grid = InitialStateSet().for_system(system).states()
    pick = grid[np.linspace(0, len(grid) - 1, a.trajs).astype(int)]
    out = {
        "stored_states": f"{len(pick)} interpreted landings x {sim.steps} steps",
        "backends": backends(system, sim, pick),
        "solvers": solvers(system, sim, pick),
    }
    if not a.skip_full:
        out["dataset"] = dataset(system, sim, grid, a.n_jobs)
    print(json.dumps(_round(out), indent=2))


if __name__ == "__main__":
    main()
