"""Safety filter latency: the compiled check against the Python check and the MPC it protects.

    python benchmarks/bench_filter.py [--calls 3000] [--steps 300] [--horizon 10]

Prints JSON, all timed in one process on one (1, 6) state per call (B = 1, as deployed):

- ``check_us``: the proposal and its check (network + nominal plant unrolled over ``horizon``,
  the input, decrease and state tests) on random states, compiled (one generated-C call) and
  the Python reference (``SafetyFilter.check``; ``--py-calls`` calls), median and p95;
- ``closed_loop``: one filtered landing of ``--steps`` steps per filter (the metrics the
  evaluation logs, :func:`pimpcs.evaluation.safety.filter_latency`): the whole step, the check
  alone, the steps that did not fall back, the fallback's solves where it acted, with
  ``fallback_rate`` and ``fallback_failures`` (failed fallback solves);
- ``mpc``: the warm-started solve of the expert over the same landing;
- ``targets``: check <= 50 us (median, compiled: on the random states and in the landing) and
  MPC warm solve / non-fallback filtered step >= 20 (medians of the same landing; medians
  resist the spikes of a loaded machine, the means are printed beside them).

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
import time

import numpy as np
import scipy.linalg
import torch

from pimpcs.deploy.filter_check import CompiledCheck
from pimpcs.evaluation.evaluate import SurrogatePolicy
from pimpcs.evaluation.safety import SafetyFilter, SafetySettings, filter_latency
from pimpcs.expert import NMPC, MPCSettings
from pimpcs.learn.model import MLP, ModelSettings
from pimpcs.simulation.scenarios import Realization
from pimpcs.simulation.simulate import SimSettings, simulate
from pimpcs.systems.planar_quadrotor import QuadrotorParams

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=3000, help="timed calls of the compiled check")
    ap.add_argument("--py-calls", type=int, default=300, help="timed calls of the Python check")
    ap.add_argument("--steps", type=int, default=300, help="steps of the closed-loop landing")
    ap.add_argument("--horizon", type=int, default=10, help="the check's horizon")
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

    s = states(a.calls)
    u, ok, _ = fast.compiled(s[: a.py_calls])
    agree = bool((ok == slow.check(s[: a.py_calls], policy(s[: a.py_calls]))).all())
    check_us = {
        "compiled": per_call_us(fast.compiled, s),
        "python": per_call_us(lambda y: slow.check(y, policy(y)), s[: a.py_calls], 20),
        "compiled_is_c": fast.compiled.compiled,
        "verdicts_agree": agree,
        "build_s": build_s,
    }

    sim = SimSettings(steps=a.steps)
    real = Realization.nominal(1, sim.steps, p)
    loop = {}
    for name, filt in (("compiled", fast), ("python", slow)):
        m = filter_latency(filt, S0, real, sim)
        m["fallback_rate"] = filt.fallback_rate()
        m["fallback_failures"] = filt.fallback_failures()
        m["fallback_solves"] = len(filt.solves)
        loop[name] = m

    expert = NMPC(p, mpc_st)
    simulate(expert, S0, p, sim)
    warm = np.array([x.wall_s for x in expert.stats[1:]]) * 1e6
    mpc = {
        "solver": expert.settings.solver,
        "solves": len(expert.stats),
        "warm_mean_us": float(warm.mean()),
        "warm_median_us": float(np.median(warm)),
        "failed": sum(not x.success for x in expert.stats),
    }
    c = loop["compiled"]
    ratio = mpc["warm_median_us"] / c["filter_pass_us_median"]
    targets = {
        "check_us_median_compiled": check_us["compiled"]["median"],
        "check_us_median_closed_loop": c["filter_check_us_median"],
        "check_le_50us": max(check_us["compiled"]["median"], c["filter_check_us_median"]) <= 50,
        "mpc_over_pass_step": ratio,
        "pass_step_ge_20x_below_mpc": ratio >= 20.0,
        "python_over_compiled_check": check_us["python"]["median"] / check_us["compiled"]["median"],
    }
    out = {
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "load_1min": os.getloadavg()[0],
            "python": platform.python_version(),
        },
        "model": "6-10-10-10-2 sigmoid MLP (random init, output layer x0.01), float64",
        "horizon": a.horizon,
        "check_us": check_us,
        "closed_loop": loop,
        "mpc": mpc,
        "targets": targets,
    }
    print(json.dumps(_round(out), indent=2))


if __name__ == "__main__":
    main()
