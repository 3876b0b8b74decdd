"""Controller latency: the surrogate in each deployable form against the MPC it replaces.

    python benchmarks/bench_controller.py [--calls 3000] [--c-calls 200000] [--c-runs 5]

Prints JSON with the median latency of one control step (one state in, one correction out)
for the paper's 6-10-10-10-2 sigmoid MLP (random init: latency does not depend on the weights)
run as TorchScript, ONNX Runtime, numpy and C through ctypes (``pimpcs.deploy.latency.runtimes``,
what the runs time), each called from Python on a (1, 6) float64 numpy state with conversions
included, as in a Python control loop; the C
function called from a C loop (no Python; median over runs of the mean per call); and the
median warm-started sqpmethod solve of the expert NMPC over one closed-loop landing from
s0 = [2, 6, 0, 0, 0, 0] (``--mpc-steps`` solves), timed in the same process. ``mpc_over``
gives MPC median / runtime median. Torch and ONNX Runtime run on one thread (latency, not
throughput). Wall-clock on this machine: compare within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from collections.abc import Callable

import numpy as np
import onnxruntime as ort
import torch

from pimpcs.deploy.c_latency import c_loop_latency
from pimpcs.deploy.latency import call_times_us, runtimes
from pimpcs.expert import NMPC
from pimpcs.learn.model import MLP, ModelSettings
from pimpcs.simulation.simulate import SimSettings, simulate
from pimpcs.systems.planar_quadrotor import QuadrotorParams


def states(n: int, seed: int = 0) -> np.ndarray:
    """Quadrotor states in the ranges of the landings: x, y, theta, xdot, ydot, thetadot."""
    lo = np.array([-4.0, 0.0, -1.0, -3.0, -3.0, -3.0])
    hi = np.array([4.0, 9.0, 1.0, 3.0, 3.0, 3.0])
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, 6))


def median_us(step: Callable[[np.ndarray], object], s: np.ndarray, warmup: int = 200) -> dict:
    """Median and p95 of per-call wall time (us) of ``step`` on single rows of ``s``."""
    t = call_times_us(step, s, len(s), warmup)
    return {"median_us": float(np.median(t)), "p95_us": float(np.percentile(t, 95))}


def _round(x: object) -> object:
    """Four significant digits for the printout."""
    if isinstance(x, dict):
        return {k: _round(v) for k, v in x.items()}
    if isinstance(x, float):
        return float(f"{x:.4g}")
    return x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=3000, help="timed calls per Python runtime")
    ap.add_argument("--c-calls", type=int, default=200_000, help="calls in the C loop")
    ap.add_argument("--c-runs", type=int, default=5, help="C loop runs (median of their means)")
    ap.add_argument("--mpc-steps", type=int, default=300, help="closed-loop MPC solves")
    a = ap.parse_args()

    torch.set_num_threads(1)
    torch.manual_seed(0)
    p = QuadrotorParams()
    model = MLP(ModelSettings(hidden=10, depth=3, activation="sigmoid"), p.nx, p.nu).eval()
    s = states(a.calls)

    # the runtimes the runs time (pimpcs.deploy.latency), here with p95 and several C loops
    with runtimes(model, p.nx) as (fns, c_file):
        ref = fns["numpy"](s[:100])
        rows = {k: np.vstack([f(s[i : i + 1]) for i in range(100)]) for k, f in fns.items()}
        agree = {k: float(np.max(np.abs(u - ref))) for k, u in rows.items()}
        latency = {k: median_us(f, s) for k, f in fns.items()}
        # each run gives the mean over its loop; the median over runs resists interference
        runs = [c_loop_latency(c_file, a.c_calls) for _ in range(a.c_runs)]
        c_loop_ns = float(np.median(runs))
        latency["c_loop"] = {"median_us": c_loop_ns / 1e3, "ns_per_call": c_loop_ns}

    expert = NMPC(p)
    simulate(expert, np.array([[2.0, 6.0, 0.0, 0.0, 0.0, 0.0]]), p, SimSettings(steps=a.mpc_steps))
    st = expert.stats
    warm = np.array([x.wall_s for x in st[1:]]) * 1e6  # st[0] is the cold start
    mpc = {
        "solver": expert.settings.solver,
        "solves": len(st),
        "cold_us": st[0].wall_s * 1e6,
        "warm_median_us": float(np.median(warm)),
        "warm_p95_us": float(np.percentile(warm, 95)),
        "failed": sum(not x.success for x in st),
        "fallbacks": sum(x.fallback_used for x in st),
    }
    out = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "onnxruntime": ort.__version__,
        },
        "model": "6-10-10-10-2 sigmoid MLP (312 parameters, random init)",
        "calls": a.calls,
        "c_loop_calls": f"{a.c_runs} x {a.c_calls}",
        "latency": latency,
        "max_abs_diff_vs_numpy": agree,
        "mpc": mpc,
        "mpc_over": {k: mpc["warm_median_us"] / v["median_us"] for k, v in latency.items()},
    }
    print(json.dumps(_round(out), indent=2))


if __name__ == "__main__":
    main()
