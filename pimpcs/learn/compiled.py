"""The training step of a stacked ensemble as one compiled C call: forward, losses, backward.

Why by hand: a step of the 312-parameter MLP on ~1,400 rows is ~230 tiny torch operations
(forward, the plant's Euler step component by component, four loss terms, autograd), ~17 us each
on one core: ~4 ms a step for the 3 seeds of a tuning trial, of which the arithmetic is well under
a tenth. ``torch.compile`` (inductor) took 41 s to compile per architecture for an 8% gain. Here
one C function does the whole step for every member, the rows of a block of 16 in the SIMD lanes:

- the MLP (any width, depth and activation of :class:`~pimpcs.learn.model.ModelSettings`, the
  input standardisation and output whitening of :class:`~pimpcs.learn.model.MLP`) written once
  in C (``step_kernel.c`` beside this module), forward and backward, gradients summed into each
  member's buffers;
- the plant and the four loss terms per row, *generated* by CasADi from the same definitions the
  MPC uses (:meth:`System.f`, :func:`~pimpcs.systems.base.euler_step`, the straight-through
  saturation, :func:`~pimpcs.systems.base.quadratic_form`, :func:`constraint_values`), with the
  gradient with respect to the network's output by CasADi's algorithmic differentiation.

The losses are those of :mod:`pimpcs.learn.losses` (means of per-row squared errors and hinges);
``tests/test_compiled.py`` checks values and gradients against torch's autograd of
:func:`~pimpcs.learn.losses.term_values`. Adam stays torch's (fused). The library is built once
per source (plant, architecture, terms, dtype) and kept in the artifact cache (``kernels/``, its
sha256 verified on load) or, without one, in a per-process temporary directory.
"""

from __future__ import annotations

import ctypes
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np
import torch

from pimpcs.learn.losses import PAPER_FORMS, LossForms, row_values
from pimpcs.learn.model import ACTIVATIONS, StackedMLP
from pimpcs.systems.base import (
    System,
    saturate,
    total_input,
)
from pimpcs.util.ccompile import cached_library, cpu_id

LANES = 16  # rows per SIMD block (16 floats: one AVX-512 register)
# step_kernel.c's `#if ACT == n` branches: the kernel's own numbering of ACTIVATIONS (checked below)
ACT_CODES = {"sigmoid": 0, "tanh": 1, "relu": 2, "elu": 3, "softplus": 4}
# -fopenmp-simd: the lanes' activation loops call glibc's vector exp / tanh (a fully unrolled
# loop would call the scalar ones); no OpenMP runtime is linked
FLAGS = ("-std=c11", "-O3", "-march=native", "-fno-math-errno", "-fopenmp-simd", "-shared", "-fPIC")
assert set(ACT_CODES) == set(ACTIVATIONS)


def _base(term: str) -> int:
    """Column of a term's per-row value: L1, L2, L3 (also L3~), L4 (also L4~)."""
    return int(term[1]) - 1


def _row_functions(
    system: System, bases: frozenset[int], forms: LossForms = PAPER_FORMS
) -> tuple[Any, Any]:
    """CasADi functions of one row: its loss values and the gradient of their weighted sum
    with respect to the network's output ``u_hat``.

    ``rows_d(s, u_hat, u_c, s+, P, scale, c) -> (l[4], g[nu])`` for a row of D and
    ``rows_a(s, u_hat, P, c) -> (l[4], g[nu])`` for an auxiliary state (L3~ / L4~ only), with
    ``l = [|u_c - u_hat|^2, |(s+ - s^+)/scale|^2, max(V(s^+) - V(s), 0)^2, |max(g(s^+), 0)|^2]``
    (``s^+`` the Euler prediction, paper eq. 4) and ``g = d(c . l)/d u_hat``. Only the terms in
    ``bases`` are built (0 elsewhere). The input saturation is straight-through as in torch
    (:func:`~pimpcs.systems.base.saturate`): the value is the plant's clip, the gradient that of
    the unclipped input, so the gradient is taken with respect to the saturated input ``v``.
    """
    # casadi is imported where used: importing this module does not load it (docs/development.md,
    # Imports)
    import casadi as ca

    nx, nu = system.nx, system.nu
    s, uh = ca.SX.sym("s", nx), ca.SX.sym("u_hat", nu)
    uc, sp = ca.SX.sym("u_c", nu), ca.SX.sym("s_plus", nx)
    P = ca.reshape(ca.SX.sym("P", nx * nx), nx, nx)  # row-major data: P', the same s'Ps
    scale, c = ca.SX.sym("scale", nx), ca.SX.sym("c", 4)
    v = ca.SX.sym("v", nu)  # stands for the saturated total input

    def values(with_data: bool) -> list[Any]:  # pimpcs.learn.losses' terms, per row
        z = ca.SX(0)
        if with_data:
            ls = row_values(s, uh, v, uc, sp, P, scale, system, forms, set(bases))
        else:  # auxiliary rows: L3~ and L4~ only
            ls = row_values(s, uh, v, None, None, P, None, system, forms, set(bases) & {2, 3})
        return [z if x is None else x for x in ls]

    # as euler_step saturates u_e + K s + u_hat
    v_val = saturate(total_input(s, uh, system), system)
    out = []
    for name, with_data in (("rows_d", True), ("rows_a", False)):
        ls = values(with_data)
        weighted = sum(c[k] * ls[k] for k in range(4))
        g = ca.gradient(weighted, uh) + ca.gradient(weighted, v)  # L1 via u_hat, the rest via v
        lvec = ca.substitute(ca.vertcat(*ls), v, v_val)
        g = ca.substitute(g, v, v_val)
        ins = [s, uh, uc, sp, ca.vec(P), scale, c] if with_data else [s, uh, ca.vec(P), c]
        names = (
            ["s", "u_hat", "u_c", "s_plus", "P", "scale", "c"]
            if with_data
            else ["s", "u_hat", "P", "c"]
        )
        out.append(ca.Function(name, ins, [lvec, g], names, ["l", "g"], {"cse": True}))
    return out[0], out[1]


# CasADi operations -> C on the lane vectors (``vreal``). Arithmetic uses GCC's vector operators;
# functions go through lane loops that GCC vectorizes (glibc's vector math where it has one).
_BINARY = {"OP_ADD": "({a} + {b})", "OP_SUB": "({a} - {b})", "OP_MUL": "({a} * {b})",
           "OP_DIV": "({a} / {b})"}  # fmt: skip
_UNARY = {"OP_ASSIGN": "{a}", "OP_NEG": "(-{a})", "OP_SQ": "({a} * {a})",
          "OP_TWICE": "({a} + {a})", "OP_INV": "(1 / {a})"}  # fmt: skip
# lane functions: operation -> C expression of a lane's x (and y), see LANE_MAP / LANE_MAP2
_LANE1 = {"OP_SIN": "SIN(x)", "OP_COS": "COS(x)", "OP_TAN": "TAN(x)", "OP_EXP": "EXP(x)",
          "OP_LOG": "LOG(x)", "OP_SQRT": "SQRT(x)", "OP_FABS": "FABS(x)", "OP_TANH": "TANH(x)",
          "OP_SINH": "SINH(x)", "OP_COSH": "COSH(x)", "OP_ASIN": "ASIN(x)", "OP_ACOS": "ACOS(x)",
          "OP_ATAN": "ATAN(x)", "OP_ASINH": "ASINH(x)", "OP_ACOSH": "ACOSH(x)",
          "OP_ATANH": "ATANH(x)", "OP_ERF": "ERF(x)", "OP_FLOOR": "FLOOR(x)",
          "OP_CEIL": "CEIL(x)", "OP_NOT": "(real)(!x)",
          "OP_SIGN": "(real)((x > 0) - (x < 0))"}  # fmt: skip
_LANE2 = {"OP_POW": "POW(x, y)", "OP_CONSTPOW": "POW(x, y)", "OP_FMIN": "(x < y ? x : y)",
          "OP_FMAX": "(x > y ? x : y)", "OP_LT": "(real)(x < y)", "OP_LE": "(real)(x <= y)",
          "OP_EQ": "(real)(x == y)", "OP_NE": "(real)(x != y)", "OP_AND": "(real)(x && y)",
          "OP_OR": "(real)(x || y)", "OP_IF_ELSE_ZERO": "(x ? y : (real)0)",
          "OP_ATAN2": "ATAN2(x, y)", "OP_COPYSIGN": "COPYSIGN(x, y)",
          "OP_FMOD": "FMOD(x, y)"}  # fmt: skip


def lane_code(F: Any, name: str, lanes: Sequence[bool]) -> tuple[str, set[str]]:
    """C function ``name`` evaluating the SX function ``F`` on LANES rows at once.

    Input ``i`` is a ``const vreal *`` (one vector per component, the rows in its lanes) where
    ``lanes[i]``, else a ``const real *`` the same for every row (broadcast); every output is a
    ``vreal *``. Written from ``F``'s instruction list (CasADi's own C code is one row at a
    time). Returns the code and the lane helpers (``lane1_*`` / ``lane2_*``) it calls.
    NotImplementedError for an operation outside the tables above (calls, ...).
    """
    import casadi as ca

    opname = {getattr(ca, k): k for k in dir(ca) if k.startswith("OP_")}
    ins = [f"const {'vreal' if lane else 'real'} *restrict i{k}" for k, lane in enumerate(lanes)]
    outs = [f"vreal *restrict o{k}" for k in range(F.n_out())]
    lines = [f"static inline void {name}({', '.join(ins + outs)}) {{"]
    if F.sz_w():
        lines.append("  vreal " + ", ".join(f"w{k}" for k in range(F.sz_w())) + ";")
    helpers: set[str] = set()
    for k in range(F.n_instructions()):
        op = opname.get(F.instruction_id(k), str(F.instruction_id(k)))
        i, o = F.instruction_input(k), F.instruction_output(k)
        if op == "OP_INPUT":
            src = f"i{i[0]}[{i[1]}]"
            rhs = src if lanes[i[0]] else f"((vreal){{0}} + {src})"
            lines.append(f"  w{o[0]} = {rhs};")
        elif op == "OP_OUTPUT":
            lines.append(f"  o{o[0]}[{o[1]}] = w{i[0]};")
        elif op == "OP_CONST":
            lines.append(f"  w{o[0]} = (vreal){{0}} + (real){float(F.instruction_constant(k))!r};")
        elif op in _BINARY:
            lines.append(f"  w{o[0]} = {_BINARY[op].format(a=f'w{i[0]}', b=f'w{i[1]}')};")
        elif op in _UNARY:
            lines.append(f"  w{o[0]} = {_UNARY[op].format(a=f'w{i[0]}')};")
        elif op in _LANE1:
            helpers.add(op)
            lines.append(f"  w{o[0]} = lane1_{op[3:].lower()}(w{i[0]});")
        elif op in _LANE2:
            helpers.add(op)
            lines.append(f"  w{o[0]} = lane2_{op[3:].lower()}(w{i[0]}, w{i[1]});")
        else:
            raise NotImplementedError(f"{name}: CasADi operation {op} has no lane code")
    lines.append("}")
    return "\n".join(lines), helpers


def lane_helpers(ops: set[str]) -> str:
    """The lane loops of ``ops`` (see :func:`lane_code`): ``LANE_MAP`` / ``LANE_MAP2`` lines."""
    return "\n".join(
        f"LANE_MAP(lane1_{op[3:].lower()}, {_LANE1[op]})" if op in _LANE1
        else f"LANE_MAP2(lane2_{op[3:].lower()}, {_LANE2[op]})"
        for op in sorted(ops)
    )  # fmt: skip


@lru_cache(maxsize=1)
def kernel_template() -> str:
    """The generic kernel's C (``step_kernel.c``, package data), with its placeholders."""
    return resources.files("pimpcs.learn").joinpath("step_kernel.c").read_text()


@dataclass(frozen=True)
class KernelSpec:
    """What a compiled step depends on (its cache key besides the source's hash)."""

    system: System
    hidden: int
    depth: int
    activation: str
    bases: tuple[int, ...]  # which of L1..L4 (0..3) some member uses
    dtype: str  # float32 | float64
    forms: LossForms = PAPER_FORMS  # the terms' forms (pimpcs.learn.losses.LossForms)


def kernel_source(ks: KernelSpec) -> str:
    """The C source of the step for ``ks``: the generic kernel with the rows' loss code."""
    rows_d, rows_a = _row_functions(ks.system, frozenset(ks.bases), ks.forms)
    code_d, h_d = lane_code(rows_d, "rows_d", [True, True, True, True, False, False, False])
    code_a, h_a = lane_code(rows_a, "rows_a", [True, True, False, False])
    real = "float" if ks.dtype == "float32" else "double"
    system = ks.system
    subs = {
        "DIM_S": system.nx, "DIM_U": system.nu, "H": ks.hidden, "NL": ks.depth + 1,
        "ACT": ACT_CODES[ks.activation], "LANES": LANES,
        "WMAX": max(system.nx, system.nu, ks.hidden),
        "REAL": real, "FLOAT": int(real == "float"),
        "ROWS": "\n\n".join([lane_helpers(h_d | h_a), code_d, code_a]),
    }  # fmt: skip
    src = kernel_template()
    for k, v in subs.items():
        src = src.replace(f"@{k}@", str(v))
    return src


@lru_cache(maxsize=32)
def _library(ks: KernelSpec, cache_root: str | None) -> ctypes.CDLL:
    """The built step for ``ks``: from the artifact cache under ``cache_root`` (``kernels/``,
    keyed by the source, the compiler, the flags and the CPU, verified by the cache's manifest)
    or built into this process's temporary directory."""
    # -march=native: a library built for one CPU may not run on another
    so = cached_library(
        kernel_source(ks), "step", FLAGS, cache_root=cache_root, group="kernels",
        key={"cpu": cpu_id()},
    )  # fmt: skip
    return ctypes.CDLL(str(so))


def _ptr(t: torch.Tensor) -> ctypes.c_void_p:
    return ctypes.c_void_p(t.data_ptr())


class CompiledStep:
    """Gradients and term sums of one batch for every member of ``stacked``, in one C call.

    Built once per training; :meth:`__call__` writes each parameter's ``.grad`` (allocated here
    once, overwritten each step: no ``zero_grad``) and returns the (M, 6) sums of the rows'
    ``l1..l4`` over D and of ``l3, l4`` over the auxiliary rows (see :func:`_row_functions`).
    """

    def __init__(
        self,
        stacked: StackedMLP,
        ks: KernelSpec,
        D: torch.Tensor,
        sa_flat: torch.Tensor | None,
        P: torch.Tensor | None,
        l2_scale: torch.Tensor | None,
        wd: torch.Tensor,
        wa: torch.Tensor,
        cache_root: str | None = None,
    ) -> None:
        self.lib = _library(ks, cache_root)
        fn = self.lib.pimpcs_step
        fn.restype = ctypes.c_int
        self.fn = fn
        system = ks.system
        dt = D.dtype
        self.M = stacked.weights[0].shape[0]
        self.D = D.contiguous()
        self.A = (
            sa_flat.contiguous() if sa_flat is not None else torch.zeros(1, system.nx, dtype=dt)
        )
        self.P = (P if P is not None else torch.zeros(system.nx, system.nx, dtype=dt)).contiguous()
        self.scale = l2_scale if l2_scale is not None else torch.ones(system.nx, dtype=dt)
        self.scale = self.scale.contiguous()
        self.wd, self.wa = wd.contiguous(), wa.contiguous()
        self.s_mean = stacked.s_mean.reshape(self.M, system.nx).contiguous()
        self.s_std = stacked.s_std.reshape(self.M, system.nx).contiguous()
        self.u_mean = stacked.u_mean.reshape(self.M, system.nu).contiguous()
        self.u_scale = stacked.u_scale.contiguous()
        for t in (*stacked.weights, *stacked.biases):
            if not t.is_contiguous():
                raise ValueError("CompiledStep: stacked weights must be contiguous")
            t.grad = torch.zeros_like(t)
        k = len(stacked.weights)
        arr = ctypes.c_void_p * k
        self.W = arr(*[t.data_ptr() for t in stacked.weights])
        self.B = arr(*[t.data_ptr() for t in stacked.biases])
        self.GW = arr(*[t.grad.data_ptr() for t in stacked.weights])
        self.GB = arr(*[t.grad.data_ptr() for t in stacked.biases])
        self.params = [*stacked.weights, *stacked.biases]  # Adam updates them in place
        self.grads = [t.grad for t in self.params]  # the buffers the C code writes
        self.sums = torch.zeros(self.M, 6, dtype=torch.float64)
        self.sums_np = self.sums.numpy()  # the same memory
        # the arguments that stay the same every step, converted once
        self._M, self._D, self._A = ctypes.c_int(self.M), _ptr(self.D), _ptr(self.A)
        self._fixed = (
            self.W, self.B, self.GW, self.GB,
            _ptr(self.s_mean), _ptr(self.s_std), _ptr(self.u_mean), _ptr(self.u_scale),
            _ptr(self.P), _ptr(self.scale), _ptr(self.wd), _ptr(self.wa), _ptr(self.sums),
        )  # fmt: skip
        self._empty = torch.zeros(self.M, 1, dtype=torch.int64)

    def __call__(self, idx: torch.Tensor, aidx: torch.Tensor | None) -> np.ndarray:
        """``idx`` (M, nb): each member's rows of D; ``aidx`` (M, kb): rows of the auxiliary
        set (or None). Both may be column slices of larger index arrays (strided rows)."""
        if any(t.grad is not g for t, g in zip(self.params, self.grads)):
            raise RuntimeError("CompiledStep: a .grad was replaced (zero_grad(set_to_none)?)")
        idx = idx if idx.stride(1) == 1 else idx.contiguous()
        a = aidx if aidx is not None else self._empty
        a = a if a.stride(1) == 1 else a.contiguous()
        kb = aidx.shape[1] if aidx is not None else 0
        rc = self.fn(
            self._M, ctypes.c_int(idx.shape[1]), ctypes.c_int(kb),
            self._D, _ptr(idx), ctypes.c_longlong(idx.stride(0)),
            self._A, _ptr(a), ctypes.c_longlong(a.stride(0)),
            *self._fixed,
        )  # fmt: skip
        if rc != 0:
            raise RuntimeError(f"pimpcs_step returned {rc}")
        return self.sums_np


def base_terms(terms: Sequence[str]) -> tuple[int, ...]:
    """Which per-row values (0..3: L1, L2, L3 / L3~, L4 / L4~) the ``terms`` need."""
    return tuple(sorted({_base(t) for t in terms}))


def term_columns(sums: np.ndarray, terms: Sequence[str], nb: int, kb: int) -> np.ndarray:
    """(M, len(terms)) batch means of ``terms`` (names of :data:`~pimpcs.learn.losses.TERMS`)
    from the (M, 6) row sums of :class:`CompiledStep`: L1..L4 over the ``nb`` rows of D, L3~ /
    L4~ over those and the ``kb`` auxiliary rows. numpy: for a few members, a few microseconds
    where torch's dispatch of the same dozen operations costs ~0.1 ms a step."""
    cols = np.empty((len(sums), len(terms)))
    for k, t in enumerate(terms):
        j = _base(t)
        cols[:, k] = (
            (sums[:, j] + sums[:, 2 + j]) / (nb + kb) if t.endswith("~") else sums[:, j] / nb
        )
    return cols


__all__ = ["CompiledStep", "KernelSpec", "base_terms", "kernel_source", "term_columns"]
