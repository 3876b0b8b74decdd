"""Per-call latency of a trained controller in each deployable runtime, measured in one process.

``runtime_latencies`` exports the model to every runtime (TorchScript, ONNX Runtime, the numpy
forward, the C export through ctypes and in a C loop) and times single-state calls, the way a
controller runs in closed loop (B = 1, each call waits for the previous one). Medians, in
microseconds; the evaluation puts them beside the MPC's median solve of the same process, so
the ratios hold on a noisy machine where absolute numbers do not.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from pimpcs.deploy.c_export import export_c, load_c_controller
from pimpcs.deploy.c_latency import c_loop_latency
from pimpcs.deploy.numpy_runtime import numpy_forward
from pimpcs.deploy.onnx_export import export_onnx
from pimpcs.learn.model import MLP, export_torchscript
from pimpcs.util.ccompile import compile_c

RUNTIMES = ("torchscript", "onnx", "numpy", "c_ctypes", "c_loop")


def call_times_us(
    fn: Callable[[np.ndarray], object], states: np.ndarray, n: int, warmup: int = 20
) -> np.ndarray:
    """Wall time of ``n`` one-state calls of ``fn`` (after ``warmup`` calls), in microseconds;
    the states cycle through the rows of ``states``."""
    k = len(states)
    for i in range(warmup):
        fn(states[i % k : i % k + 1])
    t = np.empty(n)
    for i in range(n):
        s = states[i % k : i % k + 1]
        t0 = time.perf_counter()
        fn(s)
        t[i] = time.perf_counter() - t0
    return t * 1e6


@contextmanager
def runtimes(model: MLP, nx: int) -> Iterator[tuple[dict[str, Callable], Path | None]]:
    """Each runtime of :data:`RUNTIMES` called from Python, as a one-state callable
    ``(1, nx) float64 -> u_c`` (conversions included, as in a Python control loop), and the
    exported ``controller.c`` for :func:`~pimpcs.deploy.c_latency.c_loop_latency` (None, and no
    ``c_ctypes``, without a C compiler); the exports live until the context ends."""
    # onnxruntime is imported where used: importing this module does not load it
    # (docs/development.md, Imports)
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        export_torchscript(model, str(d / "controller.pt"))
        torchscript_module = torch.jit.load(str(d / "controller.pt")).eval()
        s32 = torch.zeros(1, nx)

        def torchscript(s: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                s32.copy_(torch.from_numpy(s))
                return torchscript_module(s32).numpy()

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = 1
        sess = ort.InferenceSession(
            str(export_onnx(model, d / "controller.onnx")), opts, ["CPUExecutionProvider"]
        )
        fns: dict[str, Callable] = {
            "torchscript": torchscript,
            "onnx": lambda s: sess.run(None, {"s": s.astype(np.float32)})[0],
            "numpy": numpy_forward(model),
        }
        c: Path | None = None
        try:
            _, c = export_c(model, d)
            nu = int(model.u_mean.shape[0])
            fns["c_ctypes"] = load_c_controller(compile_c(c, d / "controller.so"), nx, nu)
        except RuntimeError:  # no C compiler on this machine
            c = None
        yield fns, c


def runtime_latencies(model: MLP, states: np.ndarray, n_calls: int = 2000) -> dict[str, float]:
    """``{runtime: median microseconds per single-state call}`` for every runtime in
    :data:`RUNTIMES` (those whose tool is missing, e.g. no C compiler, are left out)."""
    # a writable copy: torch.from_numpy warns on a read-only view (the cache's arrays are)
    states = np.array(np.atleast_2d(states), dtype=np.float64, order="C", copy=True)
    with runtimes(model, states.shape[1]) as (fns, c):
        out = {k: float(np.median(call_times_us(f, states, n_calls))) for k, f in fns.items()}
        if c is not None:
            out["c_loop"] = c_loop_latency(c, max(100_000, 50 * n_calls)) / 1e3
    return out


__all__ = ["RUNTIMES", "call_times_us", "runtime_latencies", "runtimes"]
