"""Safety filter latency: the compiled check against the Python check and the MPC it protects.

    python benchmarks/bench_filter.py [--calls 3000] [--steps 300] [--horizon 10] [--c-repeats 20]

Prints JSON, all timed in one process on one (1, 6) state per call (B = 1, as deployed):

- ``check_us``: the proposal and its check (network + nominal plant unrolled over ``horizon``,
  the input, decrease and state tests) on random states, compiled (one generated-C call) and
  the Python reference (``SafetyFilter.check``; ``--py-calls`` calls), median and p95;
- ``closed_loop``: one filtered landing of ``--steps`` steps per filter (the metrics the
  evaluation logs, :func:`pimpcs.evaluation.safety.filter_latency`): the whole step, the check
  alone, the steps that did not fall back, the fallback's solves where it acted, with
  ``fallback_rate`` and ``fallback_failures`` (failed fallback solves);
- ``mpc``: the expert over the same landing, timed like the filter as a whole policy step
  (``step_*``: the call the controller makes) and as its solve alone (``warm_*``), with the
  generated solver (the default, ``backend=auto``) and CasADi's interpreted one;
- ``deployed_c``: the exported files as a C user builds them (``filter_check.c``,
  ``mpc_fallback.c`` + ``mpc_expert.c``, ``-O2 -ffp-contract=off``), timed in a C program:
  ``<prefix>_filtered`` (a step that passes is exactly this call) on the landing's states and
  ``<prefix>_mpc_solve`` along the landing, warm-started (``--c-repeats`` passes; medians);
- ``targets``: check <= 50 us (median, compiled: on the random states and in the landing) and
  MPC step / non-fallback filtered step >= 20, per MPC (medians of the same landing; medians
  resist the spikes of a loaded machine, the means are printed beside them) and in C.

The network is the paper's 6-10-10-10-2 sigmoid MLP, random hidden layers and a small output
layer (it proposes ~0: the fixed stabilizer flies), P a Lyapunov matrix of the stabilized
attitude/velocity loop (zero on x, y), so most steps pass the check and some fall back (the
landing starts with a tilt and a sink rate). Wall-clock on this machine: compare within a run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.linalg
import torch

from pimpcs.deploy.filter_check import CompiledCheck
from pimpcs.deploy.filter_export import export_filter_c
from pimpcs.deploy.mpc_export import export_mpc_c
from pimpcs.evaluation.evaluate import SurrogatePolicy
from pimpcs.evaluation.safety import SafetyFilter, SafetySettings, filter_latency
from pimpcs.expert import NMPC, MPCSettings
from pimpcs.learn.model import MLP, ModelSettings
from pimpcs.simulation.scenarios import Realization
from pimpcs.simulation.simulate import SimSettings, simulate
from pimpcs.systems.planar_quadrotor import QuadrotorParams
from pimpcs.util.ccompile import build

S0 = np.array([[2.0, 6.0, 0.15, 0.5, -1.0, 0.0]])


def states(n: int, seed: int = 0) -> np.ndarray:
    lo = np.array([-4.0, 0.0, -1.0, -3.0, -3.0, -3.0])
    hi = np.array([4.0, 9.0, 1.0, 3.0, 3.0, 3.0])
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, 6))


def per_call_us(fn, s: np.ndarray, warmup: int = 100) -> dict[str, float]:
    for i in range(min(warmup, len(s))):
        fn(s[i : i + 1])
    t = np.empty(len(s))
    for i in range(len(s)):
        row = s[i : i + 1]
        t0 = time.perf_counter_ns()
        fn(row)
        t[i] = time.perf_counter_ns() - t0
    return {"median": float(np.median(t) / 1e3), "p95": float(np.percentile(t, 95) / 1e3)}


def mpc_steps(p: QuadrotorParams, st: MPCSettings, sim: SimSettings) -> tuple[dict, np.ndarray]:
    """The MPC flying the landing from ``S0``: per warm step the whole policy call and the
    solve alone (us), and the landing's states."""
    expert = NMPC(p, st)
    lat: list[float] = []

    def step(y: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        out = expert(y)
        lat.append(time.perf_counter() - t0)
        return out

    roll = simulate(step, S0, p, sim)
    steps = np.array(lat[1:]) * 1e6  # [0] is the cold start
    warm = np.array([x.wall_s for x in expert.stats[1:]]) * 1e6
    return {
        "backend": expert.backend,
        "solver": expert.settings.solver,
        "solves": len(expert.stats),
        "step_median_us": float(np.median(steps)),
        "step_mean_us": float(steps.mean()),
        "warm_median_us": float(np.median(warm)),
        "warm_mean_us": float(warm.mean()),
        "failed": sum(not x.success for x in expert.stats),
    }, roll.states[0]


_C_MAIN = r"""#define _POSIX_C_SOURCE 199309L /* clock_gettime under -std=c99 */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "filter_check.h"
#include "mpc_fallback.h"

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static pimpcs_mpc_state m;

int main(int argc, char **argv)
{
    FILE *f = fopen(argv[1], "rb");
    int repeats = atoi(argv[2]), n, r, i, k = 0, j = 0, passes = 0, failures = 0;
    double *y, *tc, *tm, u_c[PIMPCS_FILTER_NU], sc = 0, sm = 0, t0;
    volatile double sink = 0;
    fseek(f, 0, SEEK_END);
    n = (int)(ftell(f) / (long)(sizeof(double) * PIMPCS_FILTER_NX));
    fseek(f, 0, SEEK_SET);
    y = malloc(sizeof(double) * PIMPCS_FILTER_NX * n);
    if (fread(y, sizeof(double) * PIMPCS_FILTER_NX, n, f) != (size_t)n) return 1;
    tc = malloc(sizeof(double) * n * repeats);
    tm = malloc(sizeof(double) * n * repeats);
    for (r = 0; r < repeats; ++r) {
        for (i = 0; i < n; ++i) {
            t0 = now_ns();
            passes += pimpcs_filtered(y + i * PIMPCS_FILTER_NX, u_c);
            tc[k] = now_ns() - t0;
            sc += tc[k++];
            sink += u_c[0];
        }
    }
    for (r = 0; r < repeats; ++r) {
        pimpcs_mpc_reset(&m);
        for (i = 0; i < n; ++i) {
            t0 = now_ns();
            failures += !pimpcs_mpc_solve(&m, y + i * PIMPCS_FILTER_NX, u_c);
            t0 = now_ns() - t0;
            sink += u_c[0];
            if (i > 0) { /* the first solve of a landing is cold */
                tm[j] = t0;
                sm += tm[j++];
            }
        }
    }
    qsort(tc, k, sizeof(double), cmp);
    qsort(tm, j, sizeof(double), cmp);
    printf("%.1f %.1f %.1f %.1f", tc[k / 2], sc / k, tm[j / 2], sm / j);
    printf(" %d %d %d\n", passes, failures, k);
    return 0;
}
"""


def deployed_c(model, p, P, st: SafetySettings, mpc_st: MPCSettings, landing, repeats) -> dict:
    """``filter_check.c`` and the MPC fallback built as a C user builds them and timed in C."""
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        export_filter_c(model, p, P, st, d)
        export_mpc_c(p, mpc_st, d)
        (d / "main.c").write_text(_C_MAIN)
        np.ascontiguousarray(landing, dtype=np.float64).tofile(d / "states.bin")
        sources = [d / f for f in ("main.c", "filter_check.c", "mpc_fallback.c", "mpc_expert.c")]
        exe = build(sources, d / "bench", ("-std=c99", "-O2", "-ffp-contract=off", "-I", tmp))
        out = subprocess.run(
            [str(exe), str(d / "states.bin"), str(repeats)],
            capture_output=True, text=True, check=True,
        ).stdout.split()  # fmt: skip
    c_med, c_mean, m_med, m_mean = (float(v) / 1e3 for v in out[:4])
    passes, failures, calls = (int(v) for v in out[4:])
    return {
        "check_median_us": c_med,
        "check_mean_us": c_mean,
        "mpc_solve_median_us": m_med,
        "mpc_solve_mean_us": m_mean,
        "check_calls": calls,
        "check_passes": passes,
        "mpc_failed_solves": failures,
    }


def lyapunov_P(p: QuadrotorParams) -> np.ndarray:
    """``V = s' P s`` decreasing under ``u_c = 0`` on the stabilized states (not x, y)."""
    A, B = p.linear_discrete
    Acl = A + B @ p.K
    idx = [2, 3, 4, 5]
    sub = Acl[np.ix_(idx, idx)]
    Ps = scipy.linalg.solve_discrete_lyapunov(sub.T, np.eye(len(idx)))
    P = np.zeros((6, 6))
    P[np.ix_(idx, idx)] = Ps / np.abs(Ps).max()
    return P


def _round(x: object) -> object:
    if isinstance(x, dict):
        return {k: _round(v) for k, v in x.items()}
    if isinstance(x, float):
        return float(f"{x:.4g}") if np.isfinite(x) else None
    return x


def _check_timings(fast: SafetyFilter, slow: SafetyFilter, policy, s, py_calls, build_s) -> dict:
    """``check_us``: the compiled check and the Python reference on the random states ``s``
    (the reference on the first ``py_calls``), whether their verdicts agree, the build time."""
    u, ok, _ = fast.compiled(s[:py_calls])
    agree = bool((ok == slow.check(s[:py_calls], policy(s[:py_calls]))).all())
    return {
        "compiled": per_call_us(fast.compiled, s),
        "python": per_call_us(lambda y: slow.check(y, policy(y)), s[:py_calls], 20),
        "compiled_is_c": fast.compiled.compiled,
        "verdicts_agree": agree,
        "build_s": build_s,
    }


def _closed_loop(filters: dict[str, SafetyFilter], real, sim: SimSettings) -> dict:
    """``closed_loop``: one filtered landing from ``S0`` per filter, with its fallbacks."""
    loop = {}
    for name, filt in filters.items():
        m = filter_latency(filt, S0, real, sim)
        m["fallback_rate"] = filt.fallback_rate()
        m["fallback_failures"] = filt.fallback_failures()
        m["fallback_solves"] = len(filt.solves)
        loop[name] = m
    return loop


def _targets(check_us: dict, c: dict, mpc: dict[str, dict], cdep: dict) -> dict:
    """``targets``: check <= 50 us, and the MPC step (each MPC, and in C) >= 20 x the filter's
    step that passes."""
    pass_us = c["filter_pass_us_median"]
    targets = {
        "check_us_median_compiled": check_us["compiled"]["median"],
        "check_us_median_closed_loop": c["filter_check_us_median"],
        "check_le_50us": max(check_us["compiled"]["median"], c["filter_check_us_median"]) <= 50,
        "python_over_compiled_check": check_us["python"]["median"] / check_us["compiled"]["median"],
    }
    for name, m in mpc.items():
        targets[f"{name}_mpc_step_over_pass_step"] = m["step_median_us"] / pass_us
        targets[f"pass_step_ge_20x_below_{name}_mpc"] = m["step_median_us"] / pass_us >= 20.0
    ratio_c = cdep["mpc_solve_median_us"] / cdep["check_median_us"]
    targets["c_mpc_solve_over_c_check"] = ratio_c
    targets["c_check_ge_20x_below_c_mpc"] = ratio_c >= 20.0
    return targets


def _machine() -> dict:
    """The machine the timings ran on (compare within one run only)."""
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "load_1min": os.getloadavg()[0],
        "python": platform.python_version(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=3000, help="timed calls of the compiled check")
    ap.add_argument("--py-calls", type=int, default=300, help="timed calls of the Python check")
    ap.add_argument("--steps", type=int, default=300, help="steps of the closed-loop landing")
    ap.add_argument("--horizon", type=int, default=10, help="the check's horizon")
    ap.add_argument("--c-repeats", type=int, default=20, help="passes of the C program")
    a = ap.parse_args()

    torch.set_num_threads(1)
    torch.manual_seed(0)
    p = QuadrotorParams()
    model = MLP(ModelSettings(hidden=10, depth=3, activation="sigmoid"), p.nx, p.nu).double()
    with torch.no_grad():
        model.net[-1].weight.mul_(0.01)
        model.net[-1].bias.zero_()
    policy = SurrogatePolicy(model)
    P = lyapunov_P(p)
    st = SafetySettings(kind="filter", horizon=a.horizon, timing_episodes=1)
    mpc_st = MPCSettings()
    t0 = time.perf_counter()
    fast = SafetyFilter(policy, p, mpc_st, P, st)
    build_s = time.perf_counter() - t0
    slow = SafetyFilter(policy, p, mpc_st, P, st, compiled=False)
    assert isinstance(fast.compiled, CompiledCheck)

    check_us = _check_timings(fast, slow, policy, states(a.calls), a.py_calls, build_s)
    sim = SimSettings(steps=a.steps)
    loop = _closed_loop(
        {"compiled": fast, "python": slow}, Realization.nominal(1, sim.steps, p), sim
    )
    mpc: dict[str, dict] = {}
    mpc["generated"], landing = mpc_steps(p, replace(mpc_st, backend="auto"), sim)
    mpc["interpreted"], _ = mpc_steps(p, replace(mpc_st, backend="interpreted"), sim)
    cdep = deployed_c(model, p, P, st, mpc_st, landing, a.c_repeats)
    out = {
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": _machine(),
        "model": "6-10-10-10-2 sigmoid MLP (random init, output layer x0.01), float64",
        "horizon": a.horizon,
        "check_us": check_us,
        "closed_loop": loop,
        "mpc": mpc,
        "deployed_c": cdep,
        "targets": _targets(check_us, loop["compiled"], mpc, cdep),
    }
    print(json.dumps(_round(out), indent=2))


if __name__ == "__main__":
    main()
