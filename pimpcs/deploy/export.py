"""Deployable exports of the surrogate controller beside the TorchScript ``controller.pt``.

The point of the surrogate is that it runs where the MPC cannot: on a microcontroller or in a
hard real-time loop. TorchScript needs libtorch, so this module also writes

* ONNX (float32, dynamic batch) for ONNX Runtime and the embedded runtimes that read ONNX;
* dependency-free C99 (only ``<math.h>``, no heap) with the float64 weights as exact literals;
* a pure numpy forward, a third independent runtime to cross-check the other two.

The input standardisation and output whitening of :class:`pimpcs.learn.model.MLP` are part of every
export, so each one maps raw states to raw corrections ``u_c``. Sizes are read from the model,
never assumed, so other systems export the same way.
"""

from __future__ import annotations

import copy
import ctypes
import os
import subprocess
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pimpcs.learn.model import MLP, export_torchscript
from pimpcs.util.ccompile import build, compile_c

C_NAME = "pimpcs_controller"

# --------------------------------------------------------------------------------------------
# Weights in float64, read once from the model


@dataclass(frozen=True)
class _Activation:
    """An elementwise activation with the constants torch uses for it."""

    kind: str  # sigmoid | tanh | relu | elu | softplus
    alpha: float = 1.0  # elu
    beta: float = 1.0  # softplus
    threshold: float = 20.0  # softplus: linear above beta * x > threshold


@dataclass(frozen=True)
class _Weights:
    """The model as float64 arrays: ``u = u_mean + u_scale @ net((s - s_mean) / s_std)``."""

    s_mean: np.ndarray
    s_std: np.ndarray
    u_mean: np.ndarray
    u_scale: np.ndarray
    layers: tuple[tuple[np.ndarray, np.ndarray], ...]  # (W (out, in), b (out,))
    acts: tuple[_Activation, ...]  # one between consecutive layers

    @property
    def n_in(self) -> int:
        return self.layers[0][0].shape[1]

    @property
    def n_out(self) -> int:
        return self.layers[-1][0].shape[0]

    @property
    def max_width(self) -> int:
        return max([self.n_in] + [W.shape[0] for W, _ in self.layers])


def _activation(mod: nn.Module) -> _Activation:
    if isinstance(mod, nn.Sigmoid):
        return _Activation("sigmoid")
    if isinstance(mod, nn.Tanh):
        return _Activation("tanh")
    if isinstance(mod, nn.ReLU):
        return _Activation("relu")
    if isinstance(mod, nn.ELU):
        return _Activation("elu", alpha=float(mod.alpha))
    if isinstance(mod, nn.Softplus):
        return _Activation("softplus", beta=float(mod.beta), threshold=float(mod.threshold))
    raise ValueError(f"cannot export activation {type(mod).__name__}")


def _f64(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(device="cpu", dtype=torch.float64).numpy().copy()


def _weights(model: MLP) -> _Weights:
    """Read the alternating ``Linear, activation, ..., Linear`` stack and the buffers."""
    mods = list(model.net)
    if not mods or len(mods) % 2 == 0:
        raise ValueError("model.net must be Linear, activation, ..., Linear")
    layers, acts = [], []
    for i, mod in enumerate(mods):
        if i % 2 == 0:
            if not isinstance(mod, nn.Linear):
                raise ValueError(f"model.net[{i}] must be nn.Linear, got {type(mod).__name__}")
            b = _f64(mod.bias) if mod.bias is not None else np.zeros(mod.out_features)
            layers.append((_f64(mod.weight), b))
        else:
            acts.append(_activation(mod))
    w = _Weights(
        s_mean=_f64(model.s_mean),
        s_std=_f64(model.s_std),
        u_mean=_f64(model.u_mean),
        u_scale=_f64(model.u_scale),
        layers=tuple(layers),
        acts=tuple(acts),
    )
    for (W, _), (W2, _) in zip(w.layers[:-1], w.layers[1:]):
        if W2.shape[1] != W.shape[0]:
            raise ValueError(f"layer widths do not chain: {W.shape} then {W2.shape}")
    shapes = {
        "s_mean": (w.s_mean.shape, (w.n_in,)),
        "s_std": (w.s_std.shape, (w.n_in,)),
        "u_mean": (w.u_mean.shape, (w.n_out,)),
        "u_scale": (w.u_scale.shape, (w.n_out, w.n_out)),
    }
    for key, (got, want) in shapes.items():
        if got != want:
            raise ValueError(f"model.{key} has shape {got}, expected {want}")
    arrays = [w.s_mean, w.s_std, w.u_mean, w.u_scale, *(a for lb in w.layers for a in lb)]
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise ValueError("model has non-finite weights or normalisation; refusing to export")
    return w


# --------------------------------------------------------------------------------------------
# numpy runtime


def _np_act(a: _Activation, x: np.ndarray) -> np.ndarray:
    """Elementwise activation, branch for branch as torch computes it on the CPU."""
    if a.kind == "sigmoid":
        e = np.exp(-np.abs(x))  # stable: never exp of a large positive number
        return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    if a.kind == "tanh":
        return np.tanh(x)
    if a.kind == "relu":
        return np.where(x < 0, 0.0, x)  # NaN propagates, as in torch
    if a.kind == "elu":
        return np.where(x > 0, x, a.alpha * np.expm1(np.minimum(x, 0.0)))
    if a.kind == "softplus":
        bx = x * a.beta
        return np.where(bx > a.threshold, x, np.log1p(np.exp(np.minimum(bx, a.threshold))) / a.beta)
    raise ValueError(f"unknown activation {a.kind!r}")


def numpy_forward(model: MLP) -> Callable[[np.ndarray], np.ndarray]:
    """A float64 numpy copy of ``model``: (B, n_in) -> (B, n_out), or (n_in,) -> (n_out,).

    An independent third implementation of the forward pass (no torch at call time), used to
    cross-check the TorchScript, ONNX and C exports and to run the controller where only numpy is
    available. The weights are copied now; later changes to ``model`` do not affect it.
    """
    w = _weights(model)

    def forward(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        one = s.ndim == 1
        z = np.atleast_2d(s)
        if z.shape[1] != w.n_in:
            raise ValueError(f"states must have {w.n_in} columns, got shape {s.shape}")
        z = (z - w.s_mean) / w.s_std
        for i, (W, b) in enumerate(w.layers):
            z = z @ W.T + b
            if i < len(w.acts):
                z = _np_act(w.acts[i], z)
        u = z @ w.u_scale.T + w.u_mean
        return u[0] if one else u

    return forward


# --------------------------------------------------------------------------------------------
# ONNX


def export_onnx(model: MLP, path: str | os.PathLike[str], opset: int = 17) -> Path:
    """Save ``model`` as float32 ONNX: input ``s`` (batch, n_in) -> output ``u_c`` (batch, n_out).

    Uses the TorchScript-based exporter (``dynamo=False``): the dynamo exporter of torch 2.13
    needs ``onnxscript``, which the legacy one does not, and this graph (Gemm and elementwise ops)
    is exactly what the legacy exporter handles well. Opset 17 keeps older runtimes able to read
    it. The file is validated with ``onnx.checker`` before returning.
    """
    import onnx

    path = Path(path)
    m = copy.deepcopy(model).float().eval().cpu()
    n_in = _weights(model).n_in
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation notice
        torch.onnx.export(
            m,
            (torch.zeros(1, n_in),),
            str(path),
            input_names=["s"],
            output_names=["u_c"],
            dynamic_axes={"s": {0: "batch"}, "u_c": {0: "batch"}},
            opset_version=opset,
            dynamo=False,
        )
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    return path


# --------------------------------------------------------------------------------------------
# C99


def _lit(v: float) -> str:
    """A C double literal that parses back to exactly ``v`` (17 significant digits)."""
    s = "%.17g" % float(v)
    return s if any(c in s for c in ".en") else s + ".0"


def _c_array(name: str, a: np.ndarray) -> str:
    if a.ndim == 1:
        body = ", ".join(_lit(x) for x in a)
        return f"static const double {name}[{a.shape[0]}] = {{{body}}};\n"
    rows = ",\n".join("    {" + ", ".join(_lit(x) for x in row) + "}" for row in a)
    return f"static const double {name}[{a.shape[0]}][{a.shape[1]}] = {{\n{rows}\n}};\n"


def _c_act(a: _Activation, tag: str) -> tuple[str, str]:
    """(function name, C definition) of one activation, matching torch's CPU kernels."""
    if a.kind == "sigmoid":
        return "act_sigmoid", (
            "static double act_sigmoid(double x)\n{\n"
            "    /* stable: exp() only of non-positive arguments */\n"
            "    if (x >= 0.0) {\n        return 1.0 / (1.0 + exp(-x));\n    }\n"
            "    {\n        const double e = exp(x);\n        return e / (1.0 + e);\n    }\n}\n"
        )
    if a.kind == "tanh":
        return "act_tanh", "static double act_tanh(double x)\n{\n    return tanh(x);\n}\n"
    if a.kind == "relu":
        return "act_relu", (
            "static double act_relu(double x)\n{\n"
            "    return x < 0.0 ? 0.0 : x; /* NaN propagates, as in torch */\n}\n"
        )
    if a.kind == "elu":
        fn = f"act_elu{tag}"
        return fn, (
            f"static double {fn}(double x)\n{{\n"
            f"    return x > 0.0 ? x : {_lit(a.alpha)} * expm1(x); /* alpha = {a.alpha!r} */\n}}\n"
        )
    if a.kind == "softplus":
        fn = f"act_softplus{tag}"
        if a.beta == 1.0:
            expr = f"x > {_lit(a.threshold)} ? x : log1p(exp(x))"
        else:
            bx, beta = f"x * {_lit(a.beta)}", _lit(a.beta)
            expr = f"{bx} > {_lit(a.threshold)} ? x : log1p(exp({bx})) / {beta}"
        return fn, (
            f"static double {fn}(double x)\n{{\n"
            f"    /* beta = {a.beta!r}, linear above beta * x > threshold = {a.threshold!r} */\n"
            f"    return {expr};\n}}\n"
        )
    raise ValueError(f"unknown activation {a.kind!r}")


def _macro_prefix(name: str) -> str:
    """``pimpcs_controller`` -> ``PIMPCS`` (so ``PIMPCS_NX``); ``foo`` -> ``FOO``."""
    up = name.upper()
    return up.removesuffix("_CONTROLLER") or up


def export_c(model: MLP, out_dir: str | os.PathLike[str], name: str = C_NAME) -> tuple[Path, Path]:
    """Write ``controller.h`` and ``controller.c``: the controller as dependency-free C99.

    ``void <name>(const double *s, double *u_c);`` maps ONE raw state to its correction, with
    the normalisation included. Only ``<math.h>`` is used and no heap: two stack buffers of the
    largest layer width, so it fits hard real-time loops and microcontrollers. Weights are the
    model's, in float64, printed with 17 significant digits so they parse back exactly; the
    activations follow torch's formulas (stable sigmoid, softplus linear above its threshold,
    ELU through ``expm1``). The header defines ``<PREFIX>_NX`` and ``<PREFIX>_NU``
    (``PIMPCS_NX``/``PIMPCS_NU`` for the default name).
    """
    if not name.isidentifier() or not name.isascii():
        raise ValueError(f"C function name must be an identifier, got {name!r}")
    w = _weights(model)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    P = _macro_prefix(name)
    guard = f"{name.upper()}_H"
    widths = [w.n_in] + [W.shape[0] for W, _ in w.layers]
    arch = "-".join(map(str, widths))
    acts = sorted({a.kind for a in w.acts}) or ["none"]
    header = (
        f"/* Surrogate MPC controller {arch} ({', '.join(acts)}), generated by pimpcs.deploy.\n"
        f" * Dependency-free C99: link with -lm. Reentrant, no heap, no global state. */\n"
        f"#ifndef {guard}\n#define {guard}\n\n"
        f"#define {P}_NX {w.n_in} /* state dimension */\n"
        f"#define {P}_NU {w.n_out} /* correction dimension */\n\n"
        '#ifdef __cplusplus\nextern "C" {\n#endif\n\n'
        f"/* u_c[0..{P}_NU-1] = h(s[0..{P}_NX-1]) for one raw state; s and u_c may not alias. */\n"
        f"void {name}(const double *s, double *u_c);\n\n"
        "#ifdef __cplusplus\n}\n#endif\n\n"
        f"#endif /* {guard} */\n"
    )
    src = [
        f"/* Generated by pimpcs.deploy.export.export_c: {arch} MLP. Do not edit. */\n",
        "#include <math.h>\n\n",
        '#include "controller.h"\n\n',
        f"#define MAXW {w.max_width} /* widest layer: size of the stack buffers */\n\n",
        "/* z = (s - S_MEAN) / S_STD */\n",
        _c_array("S_MEAN", w.s_mean),
        _c_array("S_STD", w.s_std),
        "/* u_c = U_MEAN + U_SCALE @ y (output whitening) */\n",
        _c_array("U_MEAN", w.u_mean),
        _c_array("U_SCALE", w.u_scale),
        "\n",
    ]
    for i, (W, b) in enumerate(w.layers):
        src += [f"/* layer {i}: {W.shape[1]} -> {W.shape[0]} */\n"]
        src += [_c_array(f"W{i}", W), _c_array(f"B{i}", b), "\n"]
    distinct = list(dict.fromkeys(w.acts))  # usually one; a suffix only if there are more
    defs = [_c_act(a, "" if len(distinct) == 1 else f"_{i}") for i, a in enumerate(distinct)]
    src += [code + "\n" for _, code in defs]
    act_fns = [defs[distinct.index(a)][0] for a in w.acts]

    body = [
        f"void {name}(const double *s, double *u_c)\n{{\n",
        "    double a[MAXW], b[MAXW];\n    double *x = a, *y = b, *t;\n    int i, j;\n\n",
        f"    for (i = 0; i < {w.n_in}; ++i) {{\n        x[i] = (s[i] - S_MEAN[i]) / S_STD[i];\n"
        "    }\n",
    ]
    for k, (W, _) in enumerate(w.layers):
        n_o, n_i = W.shape
        act = f"{act_fns[k]}(acc)" if k < len(act_fns) else "acc"
        body += [
            f"    for (i = 0; i < {n_o}; ++i) {{\n",
            f"        double acc = B{k}[i];\n",
            f"        for (j = 0; j < {n_i}; ++j) {{\n            acc += W{k}[i][j] * x[j];\n"
            "        }\n",
            f"        y[i] = {act};\n    }}\n",
            "    t = x;\n    x = y;\n    y = t;\n",
        ]
    body += [
        f"    for (i = 0; i < {w.n_out}; ++i) {{\n",
        "        double acc = U_MEAN[i];\n",
        f"        for (j = 0; j < {w.n_out}; ++j) {{\n            acc += U_SCALE[i][j] * x[j];\n"
        "        }\n",
        "        u_c[i] = acc;\n    }\n",
        "}\n",
    ]
    h_path, c_path = out / "controller.h", out / "controller.c"
    h_path.write_text(header)
    c_path.write_text("".join(src + body))
    return h_path, c_path


def load_c_controller(
    so_path: str | os.PathLike[str], nx: int, nu: int, name: str = C_NAME
) -> Callable[[np.ndarray], np.ndarray]:
    """The compiled C controller as a Python callable: (B, nx) float64 -> (B, nu).

    Calls the one-state C function once per row through ctypes (no copies per call beyond the
    input's conversion to contiguous float64), so one-row calls measure the C path's overhead.
    """
    lib = ctypes.CDLL(str(Path(so_path).resolve()))
    fn = getattr(lib, name)
    fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    fn.restype = None
    step_in, step_out = nx * 8, nu * 8

    def forward(s: np.ndarray) -> np.ndarray:
        s = np.ascontiguousarray(np.atleast_2d(s), dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != nx:
            raise ValueError(f"states must have shape (B, {nx}), got {s.shape}")
        u = np.empty((s.shape[0], nu))
        ps, pu = s.ctypes.data, u.ctypes.data
        for i in range(s.shape[0]):
            fn(ps + i * step_in, pu + i * step_out)
        return u

    forward._lib = lib  # type: ignore[attr-defined]  # keep the library loaded
    return forward


_HARNESS = r"""#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "controller.h"

static volatile double sink;

int main(int argc, char **argv)
{
    const long n = argc > 1 ? strtol(argv[1], NULL, 10) : 100000;
    double s[%(P)s_NX], u[%(P)s_NU], acc = 0.0;
    struct timespec t0, t1;
    long k;
    int i;
    for (i = 0; i < %(P)s_NU; ++i) {
        u[i] = 0.0;
    }
    for (k = 0; k < 1000 + n; ++k) {
        if (k == 1000) {
            clock_gettime(CLOCK_MONOTONIC, &t0);
        }
        /* the next state depends on the last output and on k: calls can neither be hoisted
           nor overlapped, as in a closed loop */
        for (i = 0; i < %(P)s_NX; ++i) {
            s[i] = 0.3 * (i + 1) - 1.0 + 1e-3 * u[i %% %(P)s_NU] + 1e-6 * (double)(k & 1023);
        }
        %(name)s(s, u);
        acc += u[0];
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    sink = acc;
    printf("%%.6f\n", ((double)(t1.tv_sec - t0.tv_sec) * 1e9
                       + (double)(t1.tv_nsec - t0.tv_nsec)) / (double)n);
    return 0;
}
"""


def c_loop_latency(c_file: str | os.PathLike[str], n_calls: int, name: str = C_NAME) -> float:
    """Nanoseconds per call of the C controller called ``n_calls`` times from a C loop.

    The latency the controller has on a real-time target, without Python's call overhead:
    each input depends on the previous output, the outputs go to a ``volatile`` sink, and
    the time is taken with ``clock_gettime(CLOCK_MONOTONIC)`` inside the program (after 1000
    warm-up calls). Built with ``-O2``, the controller in its own translation unit.
    """
    if n_calls < 1:
        raise ValueError(f"n_calls must be >= 1, got {n_calls}")
    c_file = Path(c_file).resolve()
    with tempfile.TemporaryDirectory() as tmp:
        main_c, exe = Path(tmp) / "bench_main.c", Path(tmp) / "bench"
        main_c.write_text(_HARNESS % {"P": _macro_prefix(name), "name": name})
        build([main_c, c_file], exe, ("-std=c99", "-O2", "-I", str(c_file.parent)))
        r = subprocess.run([str(exe), str(n_calls)], capture_output=True, text=True, check=True)
        return float(r.stdout.strip())


# --------------------------------------------------------------------------------------------


def export_all(model: MLP, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write every deployable form into ``out_dir``: controller.pt, .onnx, .h and .c."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    export_torchscript(model, str(out / "controller.pt"))
    h, c = export_c(model, out)
    return {
        "torchscript": out / "controller.pt",
        "onnx": export_onnx(model, out / "controller.onnx"),
        "c_header": h,
        "c_source": c,
    }


__all__ = [
    "C_NAME",
    "c_loop_latency",
    "compile_c",
    "export_all",
    "export_c",
    "export_onnx",
    "load_c_controller",
    "numpy_forward",
]
