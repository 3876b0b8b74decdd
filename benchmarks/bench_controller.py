"""Controller latency: the surrogate in each deployable form against the MPC it replaces.

    python benchmarks/bench_controller.py [--calls 3000] [--c-calls 200000] [--c-runs 5]

Prints JSON with the median latency of one control step (one state in, one correction out)
for the paper's 6-10-10-10-2 sigmoid MLP (random init: latency does not depend on the weights)
run as TorchScript, ONNX Runtime, numpy and C through ctypes, each called from Python on a
(1, 6) float64 numpy state with conversions included, as in a Python control loop; the C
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
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from pimpcs.deploy.c_export import export_c, load_c_controller
from pimpcs.deploy.c_latency import c_loop_latency
from pimpcs.deploy.numpy_runtime import numpy_forward
from pimpcs.deploy.onnx_export import export_onnx
from pimpcs.expert import NMPC
from pimpcs.learn.model import MLP, ModelSettings, export_torchscript
from pimpcs.simulation.simulate import SimSettings, simulate
from pimpcs.systems.planar_quadrotor import QuadrotorParams
from pimpcs.util.ccompile import compile_c


def states(n: int, seed: int = 0) -> np.ndarray:
    """Quadrotor states in the ranges of the landings: x, y, theta, xdot, ydot, thetadot."""
    lo = np.array([-4.0, 0.0, -1.0, -3.0, -3.0, -3.0])
    hi = np.array([4.0, 9.0, 1.0, 3.0, 3.0, 3.0])
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, 6))


def median_us(step: Callable[[np.ndarray], object], s: np.ndarray, warmup: int = 200) -> dict:
    """Median and p95 of per-call wall time (us) of ``step`` on single rows of ``s``."""
    for i in range(min(warmup, len(s))):
        step(s[i : i + 1])
    t = np.empty(len(s))
    for i in range(len(s)):
        row = s[i : i + 1]
        t0 = time.perf_counter_ns()
        step(row)
        t[i] = time.perf_counter_ns() - t0
    return {"median_us": float(np.median(t) / 1e3), "p95_us": float(np.percentile(t, 95) / 1e3)}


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

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        export_torchscript(model, str(d / "controller.pt"))
        export_onnx(model, d / "controller.onnx")
        _, c_file = export_c(model, d)
        so = compile_c(c_file, d / "controller.so")

        ts = torch.jit.load(str(d / "controller.pt"))
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = 1
        sess = ort.InferenceSession(
            str(d / "controller.onnx"), opts, providers=["CPUExecutionProvider"]
        )
        c_fn = load_c_controller(so, 6, 2)
        np_fn = numpy_forward(model)

        def ts_step(x: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                return ts(torch.from_numpy(x.astype(np.float32))).numpy()

        def onnx_step(x: np.ndarray) -> np.ndarray:
            return sess.run(["u_c"], {"s": x.astype(np.float32)})[0]

        runtimes = {
            "torchscript": ts_step,
            "onnxruntime": onnx_step,
            "numpy": np_fn,
            "c_ctypes": c_fn,
        }
        ref = np_fn(s[:100])
        agree = {k: float(np.max(np.abs(f(s[:100]) - ref))) for k, f in runtimes.items()}
        latency = {k: median_us(f, s) for k, f in runtimes.items()}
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
