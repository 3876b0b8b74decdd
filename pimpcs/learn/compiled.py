"""The training step of a stacked ensemble as one compiled C call: forward, losses, backward.

Why by hand: a step of the 312-parameter MLP on ~1,400 rows is ~230 tiny torch operations
(forward, the plant's Euler step component by component, four loss terms, autograd), ~17 us each
on one core: ~4 ms a step for the 3 seeds of a tuning trial, of which the arithmetic is well under
a tenth. ``torch.compile`` (inductor) took 41 s to compile per architecture for an 8% gain. Here
one C function does the whole step for every member, the rows of a block of 16 in the SIMD lanes:

- the MLP (any width, depth and activation of :class:`~pimpcs.learn.model.ModelSettings`, the
  input standardisation and output whitening of :class:`~pimpcs.learn.model.MLP`) written once
  in C below, forward and backward, gradients summed into each member's buffers;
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

import atexit
import ctypes
import hashlib
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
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
from pimpcs.util.ccompile import c_compiler

LANES = 16  # rows per SIMD block (16 floats: one AVX-512 register)
ACT_CODES = {"sigmoid": 0, "tanh": 1, "relu": 2, "elu": 3, "softplus": 4}
# -fopenmp-simd: the lanes' activation loops call glibc's vector exp / tanh (a fully unrolled
# loop would call the scalar ones); no OpenMP runtime is linked
FLAGS = ("-std=c11", "-O3", "-march=native", "-fno-math-errno", "-fopenmp-simd", "-shared", "-fPIC")
assert set(ACT_CODES) == set(ACTIVATIONS)


def _base(term: str) -> int:
    """Column of a term's per-row value: L1, L2, L3 (also L3~), L4 (also L4~)."""
    return int(term[1]) - 1


def _row_functions(
    p: System, bases: frozenset[int], forms: LossForms = PAPER_FORMS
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
    import casadi as ca

    nx, nu = p.nx, p.nu
    s, uh = ca.SX.sym("s", nx), ca.SX.sym("u_hat", nu)
    uc, sp = ca.SX.sym("u_c", nu), ca.SX.sym("s_plus", nx)
    P = ca.reshape(ca.SX.sym("P", nx * nx), nx, nx)  # row-major data: P', the same s'Ps
    scale, c = ca.SX.sym("scale", nx), ca.SX.sym("c", 4)
    v = ca.SX.sym("v", nu)  # stands for the saturated total input

    def values(with_data: bool) -> list[Any]:  # pimpcs.learn.losses' terms, per row
        z = ca.SX(0)
        if with_data:
            ls = row_values(s, uh, v, uc, sp, P, scale, p, forms, set(bases))
        else:  # auxiliary rows: L3~ and L4~ only
            ls = row_values(s, uh, v, None, None, P, None, p, forms, set(bases) & {2, 3})
        return [z if x is None else x for x in ls]

    v_val = saturate(total_input(s, uh, p), p)  # as euler_step saturates u_e + K s + u_hat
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


_KERNEL = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>
#define DIM_S @DIM_S@
#define DIM_U @DIM_U@
#define H @H@
#define NL @NL@ /* linear layers: depth + 1 */
#define ACT @ACT@
#define LANES @LANES@
#define WMAX @WMAX@
typedef @REAL@ real;
typedef long long idx_t;
#if @FLOAT@
#define F_(name) name##f
#else
#define F_(name) name
#endif
#define SIN F_(sin)
#define COS F_(cos)
#define TAN F_(tan)
#define EXP F_(exp)
#define LOG F_(log)
#define SQRT F_(sqrt)
#define FABS F_(fabs)
#define TANH F_(tanh)
#define SINH F_(sinh)
#define COSH F_(cosh)
#define ASIN F_(asin)
#define ACOS F_(acos)
#define ATAN F_(atan)
#define ASINH F_(asinh)
#define ACOSH F_(acosh)
#define ATANH F_(atanh)
#define ERF F_(erf)
#define FLOOR F_(floor)
#define CEIL F_(ceil)
#define POW F_(pow)
#define ATAN2 F_(atan2)
#define COPYSIGN F_(copysign)
#define FMOD F_(fmod)
#define EXPM1 F_(expm1)
#define LOG1P F_(log1p)
#if defined(__x86_64__) && defined(__GLIBC__) && !defined(__FAST_MATH__)
/* glibc's vector math (libmvec): math.h declares it only under -ffast-math, which would also
   assume finite values (the divergence check needs NaN and inf). A variant this glibc lacks
   fails the library's load (the training then falls back to torch, logged). */
#define SIMD_ __attribute__((__simd__("notinbranch")))
SIMD_ real SIN(real); SIMD_ real COS(real); SIMD_ real TAN(real); SIMD_ real EXP(real);
SIMD_ real LOG(real); SIMD_ real TANH(real); SIMD_ real SINH(real); SIMD_ real COSH(real);
SIMD_ real ASIN(real); SIMD_ real ACOS(real); SIMD_ real ATAN(real); SIMD_ real ASINH(real);
SIMD_ real ACOSH(real); SIMD_ real ATANH(real); SIMD_ real ERF(real); SIMD_ real EXPM1(real);
SIMD_ real LOG1P(real); SIMD_ real POW(real, real); SIMD_ real ATAN2(real, real);
#endif

/* LANES rows side by side: GCC's vector extension (AVX-512 registers on this machine) */
typedef real vreal __attribute__((vector_size(LANES * sizeof(real))));

/* name(v): expr of each lane x (and y of a second vector w) as one vector; a loop GCC
   vectorizes, calling glibc's vector math where the expression has a function */
#define LANE_MAP(name, expr)                                     \
  static inline vreal name(vreal v) {                            \
    real x_[LANES], r_[LANES];                                   \
    memcpy(x_, &v, sizeof v);                                    \
    _Pragma("omp simd") for (int l = 0; l < LANES; l++) {        \
      const real x = x_[l];                                      \
      r_[l] = (expr);                                            \
    }                                                            \
    memcpy(&v, r_, sizeof v);                                    \
    return v;                                                    \
  }
#define LANE_MAP2(name, expr)                                    \
  static inline vreal name(vreal v, vreal w) {                   \
    real x_[LANES], y_[LANES], r_[LANES];                        \
    memcpy(x_, &v, sizeof v);                                    \
    memcpy(y_, &w, sizeof w);                                    \
    _Pragma("omp simd") for (int l = 0; l < LANES; l++) {        \
      const real x = x_[l], y = y_[l];                           \
      r_[l] = (expr);                                            \
    }                                                            \
    memcpy(&v, r_, sizeof v);                                    \
    return v;                                                    \
  }

@ROWS@

static inline real act(real x) {
#if ACT == 0
  return (real)1 / ((real)1 + EXP(-x));
#elif ACT == 1
  return TANH(x);
#elif ACT == 2
  return x > 0 ? x : (real)0;
#elif ACT == 3
  return x > 0 ? x : EXPM1(x);
#else
  return x > 20 ? x : LOG1P(EXP(x)); /* torch's softplus: beta 1, threshold 20 */
#endif
}

/* the derivative from the activation's output y */
static inline real dact(real y) {
#if ACT == 0
  return y * ((real)1 - y);
#elif ACT == 1
  return (real)1 - y * y;
#elif ACT == 2
  return y > 0 ? (real)1 : (real)0;
#elif ACT == 3
  return y > 0 ? (real)1 : y + (real)1;
#else
  return y > 20 ? (real)1 : -EXPM1(-y);
#endif
}

static int width_in(int j) { return j == 0 ? DIM_S : H; }
static int width_out(int j) { return j == NL - 1 ? DIM_U : H; }

LANE_MAP(vact, act(x))
LANE_MAP(vdact, dact(x))

static inline real hsum(vreal v) {
  real x[LANES], s = 0;
  memcpy(x, &v, sizeof v);
  for (int l = 0; l < LANES; l++) s += x[l];
  return s;
}

typedef struct {
  const real *W[NL], *B[NL];  /* member's weights (out, in) and biases (out) */
  vreal *gw[NL], *gb[NL];     /* their gradients, per lane (summed over lanes at the end) */
  const real *s_mean, *s_std, *u_mean, *u_scale;
  const real *P, *scale;
  real cd[4], ca[4];          /* per-row coefficients of D rows and auxiliary rows */
  double *sums;               /* l1..l4 over D rows, then l3, l4 over auxiliary rows */
} member_t;

/* One block of up to LANES rows (pointers rows[l], nl of them valid) through the member. */
static void block(const member_t *m, const real *const *rows, int nl, int aux) {
  vreal a[NL][WMAX]; /* a[j]: the input of layer j (a[0] the standardised state) */
  vreal g[WMAX], gp[WMAX], net[DIM_U], gu[DIM_U], uh[DIM_U], lv[4];
  vreal X[2 * DIM_S + DIM_U]; /* the rows' components: s (| u_c | s+ for rows of D) */
  const int nc = aux ? DIM_S : 2 * DIM_S + DIM_U;
  for (int c = 0; c < nc; c++) {
    real x[LANES];
    for (int l = 0; l < LANES; l++) x[l] = rows[l < nl ? l : 0][c];
    memcpy(&X[c], x, sizeof x);
  }
  for (int i = 0; i < DIM_S; i++) a[0][i] = (X[i] - m->s_mean[i]) / m->s_std[i];
  for (int j = 0; j < NL; j++) {
    const int ni = width_in(j), no = width_out(j);
    const real *W = m->W[j], *B = m->B[j];
    for (int o = 0; o < no; o++) {
      vreal z = (vreal){0} + B[o];
      for (int i = 0; i < ni; i++) z += W[o * ni + i] * a[j][i];
      if (j < NL - 1)
        a[j + 1][o] = vact(z);
      else
        net[o] = z;
    }
  }
  /* u_hat = u_mean + u_scale net; the rows' losses and their gradient (from CasADi) */
  for (int k = 0; k < DIM_U; k++) {
    vreal u = (vreal){0} + m->u_mean[k];
    for (int o = 0; o < DIM_U; o++) u += m->u_scale[k * DIM_U + o] * net[o];
    uh[k] = u;
  }
  if (aux)
    rows_a(X, uh, m->P, m->ca, lv, gu);
  else
    rows_d(X, uh, X + DIM_S, X + DIM_S + DIM_U, m->P, m->scale, m->cd, lv, gu);
  real lx[4][LANES];
  for (int k = 0; k < 4; k++) memcpy(lx[k], &lv[k], sizeof lv[k]);
  for (int l = 0; l < nl; l++) { /* the valid lanes, in order */
    if (aux) {
      m->sums[4] += lx[2][l];
      m->sums[5] += lx[3][l];
    } else {
      for (int k = 0; k < 4; k++) m->sums[k] += lx[k][l];
    }
  }
  if (nl < LANES) { /* padded lanes (copies of row 0): no gradient */
    for (int k = 0; k < DIM_U; k++) {
      real x[LANES];
      memcpy(x, &gu[k], sizeof x);
      for (int l = nl; l < LANES; l++) x[l] = 0;
      memcpy(&gu[k], x, sizeof x);
    }
  }
  /* backward */
  for (int o = 0; o < DIM_U; o++) {
    vreal s = (vreal){0};
    for (int k = 0; k < DIM_U; k++) s += m->u_scale[k * DIM_U + o] * gu[k];
    g[o] = s;
  }
  for (int j = NL - 1; j >= 0; j--) {
    const int ni = width_in(j), no = width_out(j);
    const real *W = m->W[j];
    vreal *gw = m->gw[j], *gb = m->gb[j];
    for (int o = 0; o < no; o++) {
      gb[o] += g[o];
      for (int i = 0; i < ni; i++) gw[o * ni + i] += g[o] * a[j][i];
    }
    if (j == 0) break;
    for (int i = 0; i < ni; i++) {
      vreal s = (vreal){0};
      for (int o = 0; o < no; o++) s += W[o * ni + i] * g[o];
      gp[i] = s * vdact(a[j][i]);
    }
    memcpy(g, gp, sizeof(vreal) * ni);
  }
}

/* One optimiser step's gradients of M members: member i's rows of D are
   D[perm[i * ps + r]] (r < nb; rows s | u_c | s+), its auxiliary rows A[aperm[i * as + r]]
   (r < kb). W[j], B[j]: layer j's stacked weights (M, out, in) and biases (M, out);
   GW, GB the same shapes (overwritten). s_mean (M, DIM_S), s_std (M, DIM_S), u_mean (M, DIM_U),
   u_scale (M, DIM_U, DIM_U); wd (M, 4): weights of L1, L2, L3, L4 (means over D) and wa (M, 2): of
   L3~, L4~ (means over D and the auxiliary rows), 0 where a member has no such term.
   sums (M, 6): the sums of the rows' l1..l4 over D, then of l3, l4 over the auxiliary rows.
   Returns 0, or -1 when out of memory. */
int pimpcs_step(int M, int nb, int kb, const real *D, const idx_t *perm, idx_t ps,
                const real *A, const idx_t *aperm, idx_t as,
                const real *const *W, const real *const *B, real *const *GW, real *const *GB,
                const real *s_mean, const real *s_std, const real *u_mean, const real *u_scale,
                const real *P, const real *scale, const real *wd, const real *wa,
                double *sums) {
  const int ld = 2 * DIM_S + DIM_U;
  int n_acc = 0;
  for (int j = 0; j < NL; j++) n_acc += width_in(j) * width_out(j) + width_out(j);
  vreal *acc = aligned_alloc(sizeof(vreal), sizeof(vreal) * n_acc);
  if (!acc) return -1;
  for (int i = 0; i < M; i++) {
    member_t m;
    memset(acc, 0, sizeof(vreal) * n_acc);
    vreal *next = acc;
    for (int j = 0; j < NL; j++) {
      const int sz = width_in(j) * width_out(j), no = width_out(j);
      m.W[j] = W[j] + (idx_t)i * sz;
      m.B[j] = B[j] + (idx_t)i * no;
      m.gw[j] = next;
      m.gb[j] = next + sz;
      next += sz + no;
    }
    m.s_mean = s_mean + i * DIM_S;
    m.s_std = s_std + i * DIM_S;
    m.u_mean = u_mean + i * DIM_U;
    m.u_scale = u_scale + i * DIM_U * DIM_U;
    m.P = P;
    m.scale = scale;
    const real nd = (real)nb, na = (real)(nb + kb);
    for (int k = 0; k < 4; k++) m.cd[k] = wd[i * 4 + k] / nd;
    m.cd[2] += wa[i * 2] / na;
    m.cd[3] += wa[i * 2 + 1] / na;
    m.ca[0] = m.ca[1] = 0;
    m.ca[2] = wa[i * 2] / na;
    m.ca[3] = wa[i * 2 + 1] / na;
    m.sums = sums + i * 6;
    for (int k = 0; k < 6; k++) m.sums[k] = 0;
    const real *rows[LANES];
    for (int r0 = 0; r0 < nb; r0 += LANES) {
      const int nl = nb - r0 < LANES ? nb - r0 : LANES;
      for (int l = 0; l < nl; l++) rows[l] = D + perm[(idx_t)i * ps + r0 + l] * ld;
      block(&m, rows, nl, 0);
    }
    for (int r0 = 0; r0 < kb; r0 += LANES) {
      const int nl = kb - r0 < LANES ? kb - r0 : LANES;
      for (int l = 0; l < nl; l++) rows[l] = A + aperm[(idx_t)i * as + r0 + l] * DIM_S;
      block(&m, rows, nl, 1);
    }
    for (int j = 0; j < NL; j++) {
      const int sz = width_in(j) * width_out(j), no = width_out(j);
      real *gw = GW[j] + (idx_t)i * sz, *gb = GB[j] + (idx_t)i * no;
      for (int k = 0; k < sz; k++) gw[k] = hsum(m.gw[j][k]);
      for (int k = 0; k < no; k++) gb[k] = hsum(m.gb[j][k]);
    }
  }
  free(acc);
  return 0;
}

"""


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
    p = ks.system
    subs = {
        "DIM_S": p.nx, "DIM_U": p.nu, "H": ks.hidden, "NL": ks.depth + 1,
        "ACT": ACT_CODES[ks.activation], "LANES": LANES, "WMAX": max(p.nx, p.nu, ks.hidden),
        "REAL": real, "FLOAT": int(real == "float"),
        "ROWS": "\n\n".join([lane_helpers(h_d | h_a), code_d, code_a]),
    }  # fmt: skip
    src = _KERNEL
    for k, v in subs.items():
        src = src.replace(f"@{k}@", str(v))
    return src


_TMP: list[Path] = []


def _tmp_dir() -> Path:
    if not _TMP:
        _TMP.append(Path(tempfile.mkdtemp(prefix="pimpcs-kernel-")))
        atexit.register(shutil.rmtree, _TMP[0], True)
    return _TMP[0]


def _build(src: str, out: Path) -> None:
    c = out.with_suffix(".c")
    c.write_text(src)
    cmd = [c_compiler(), *FLAGS, str(c), "-o", str(out), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")


@lru_cache(maxsize=1)
def _cpu_id() -> str:
    """The machine and its CPU's model and feature flags (Linux), hashed."""
    info = platform.machine()
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        info += "".join(sorted({ln for ln in lines if ln.startswith(("model name", "flags"))}))
    except OSError:
        info += platform.processor()
    return hashlib.sha256(info.encode()).hexdigest()[:16]


@lru_cache(maxsize=32)
def _library(ks: KernelSpec, cache_root: str | None) -> ctypes.CDLL:
    """The built step for ``ks``: from the artifact cache under ``cache_root`` (keyed by the
    source's and the compiler's identity, verified by the cache's manifest) or built into this
    process's temporary directory."""
    src = kernel_source(ks)
    cc = c_compiler()
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
    key = {
        "source_sha256": hashlib.sha256(src.encode()).hexdigest(),
        "compiler": version.splitlines()[0] if version else cc,
        "flags": list(FLAGS),
        "cpu": _cpu_id(),  # -march=native: a library built for one CPU may not run on another
    }
    if cache_root is None:
        out = _tmp_dir() / f"step_{key['source_sha256'][:16]}.so"
        if not out.exists():
            _build(src, out)
        return ctypes.CDLL(str(out))
    from pimpcs.util.cache import ArtifactCache

    def produce() -> bytes:
        with tempfile.TemporaryDirectory(prefix="pimpcs-kernel-") as d:
            so = Path(d) / "step.so"
            _build(src, so)
            return so.read_bytes()

    def save(blob: bytes, entry: Path) -> None:
        (entry / "step.so").write_bytes(blob)
        (entry / "step.c").write_text(src)

    def load(entry: Path) -> bytes:
        return (entry / "step.so").read_bytes()

    # on a miss the value is the produced bytes: load the entry's file either way
    _, entry, _ = ArtifactCache(cache_root).get_or_create("kernels", key, produce, save, load)
    return ctypes.CDLL(str(entry / "step.so"))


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
        p = ks.system
        dt = D.dtype
        self.M = stacked.weights[0].shape[0]
        self.D = D.contiguous()
        self.A = sa_flat.contiguous() if sa_flat is not None else torch.zeros(1, p.nx, dtype=dt)
        self.P = (P if P is not None else torch.zeros(p.nx, p.nx, dtype=dt)).contiguous()
        self.scale = l2_scale if l2_scale is not None else torch.ones(p.nx, dtype=dt)
        self.scale = self.scale.contiguous()
        self.wd, self.wa = wd.contiguous(), wa.contiguous()
        self.s_mean = stacked.s_mean.reshape(self.M, p.nx).contiguous()
        self.s_std = stacked.s_std.reshape(self.M, p.nx).contiguous()
        self.u_mean = stacked.u_mean.reshape(self.M, p.nu).contiguous()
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
