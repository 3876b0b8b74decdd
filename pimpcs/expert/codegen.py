"""The MPC expert's NLP solver as CasADi-generated C.

CasADi generates the whole ``sqpmethod`` + ``qrqp`` solver of an NLP as one C file (the SQP
loop, the QP solver and the NLP's functions and derivatives as straight-line code); with it this
module generates ``<name>_check``, the solver's success criterion at a returned point (from the
constraints and the gradient of the Lagrangian, :func:`kkt_function`), because the generated
solver returns no status: it stops at convergence, at ``max_iter`` or on a tiny step, and says
nothing about which. :class:`GeneratedSolver` therefore decides success itself with the
interpreted solver's own criterion, ``pr_inf < tol_pr`` and ``du_inf < tol_du`` (CasADi's
defaults, 1e-6), evaluated on the returned point and multipliers.

Two additions to CasADi's output, each found by its exact text (a CasADi version that lays the
code out differently gets the file unchanged, and the solver is only slower or reports no
iteration count):

* the SQP loop's iteration count, stored per memory slot in ``<name>_iterations``;
* **a factorization reused while the active set is unchanged**. qrqp factorizes its KKT matrix
  (a sparse Householder QR, about two thirds of a generated solve) at every pass of its
  active-set loop, also the last one, which only confirms that the full step just taken changed
  no bound: a warm-started MPC's QP is mostly one step and two factorizations of the same
  matrix. Within one QP the matrix is a function of the active set alone (``H`` and ``A`` are
  fixed; an entry's column is ``H``/``A``'s or a unit one by whether its multiplier is zero), so
  the patched ``casadi_qrqp_factorize`` keeps the set it factorized and skips the QR when it is
  the same: the same factors, so the same iterates bit for bit (tests/test_expert_codegen.py),
  with about half the QRs. The set lives in qrqp's per-call data (no global state); the
  singular-step path, which refactorizes a transposed matrix into the same buffers, forgets it.
  No other solver of CasADi does this reuse, hence the patch (CasADi's interpreted qrqp, run by
  ``backend=interpreted``, factorizes every pass).

The C file is compiled once per (system, settings) by the system compiler and kept in the artifact
cache under ``expert_solvers/`` (keyed by the source's sha256, the compiler, the flags and the
CasADi version, verified on load) like the training kernels; without a cache root, once per
process. The library is called through ctypes with buffers allocated once per solver and the
NLP's bounds written once (a solve writes only the initial state, the guess and the
multipliers): no CasADi or Python objects on the hot path, which is about a third of an
interpreted solve's wall time.

Interpreted and generated solvers run the same algorithm on the same NLP with the same options;
their iterates agree to rounding (tests/test_expert_codegen.py checks stored closed-loop states).
"""

from __future__ import annotations

import ctypes
import logging
import math
import re
import weakref
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from pimpcs.util.ccompile import c_compiler, cached_library

log = logging.getLogger(__name__)

NAME = "pimpcs_mpc"  # C symbols: pimpcs_mpc (the solver), pimpcs_mpc_check
# memory slots: one per live solver of a process (each NMPC checks one out, freed with it)
SLOTS = 256
FLAGS = ("-std=c99", "-O2", "-shared", "-fPIC", f"-DCASADI_MAX_NUM_THREADS={SLOTS}")
TOL = 1e-6  # sqpmethod's tol_pr and tol_du defaults: its success criterion

_P = ctypes.POINTER(ctypes.c_double)
_I = ctypes.c_longlong  # casadi_int


_END_OF_SQP = re.compile(r"\n(\s*)casadi_copy\(d_nlp\.z, \d+, d_nlp\.x\);")

# qrqp's runtime as CasADi 3.8 emits it: the data struct's last field, the two functions that
# start a QP and a singular step, and the factorization (the texts the reuse is added at)
_QRQP_DATA = "struct casadi_qrqp_data {"
_QRQP_DATA_END = "  casadi_int iter;\n};\n"
_QRQP_STARTS = (
    "int casadi_qrqp_reset(struct casadi_qrqp_data* d) {\n",
    "int casadi_qrqp_singular_step(struct casadi_qrqp_data* d) {\n",
)
_QRQP_FACTORIZE = (
    "  casadi_qrqp_kkt(d);\n"
    "  casadi_qr(p->sp_kkt, d->nz_kkt, d->w, p->sp_v, d->nz_v, p->sp_r,\n"
    "            d->nz_r, d->beta, p->prinv, p->pc);\n"
)


def _store_iterations(src: str) -> str:
    """The SQP loop's iteration count stored per memory slot in ``<NAME>_iterations`` (CasADi
    keeps it in a local), where the loop ends; unchanged if the loop is laid out differently
    (the count is then not reported, -1)."""
    m = _END_OF_SQP.search(src)
    if m is None:
        return src
    store = f"\n{m.group(1)}{NAME}_iterations[mem] = iter_count;"
    src = src[: m.start()] + store + src[m.start() :]
    decl = f"CASADI_SYMBOL_EXPORT casadi_int {NAME}_iterations[CASADI_MAX_NUM_THREADS];\n"
    first_fn = src.index("static int casadi_f0(")
    # the declaration before the solver's function (the memory macros are defined above it)
    head = src.rfind("\n/*", 0, first_fn)
    head = first_fn if head < 0 else head + 1
    return src[:head] + decl + src[head:]


def _reuse_factorization(src: str, nz: int) -> str:
    """qrqp's KKT factorization skipped where the active set is the one last factorized in the
    same QP (module docstring); unchanged where any of the texts it patches is not found once.
    ``nz``: the QP's variables plus constraints, the size of the set kept."""
    data = src.find(_QRQP_DATA)
    end = src.find(_QRQP_DATA_END, data)
    if data < 0 or end < 0 or src.count(_QRQP_FACTORIZE) != 1:
        return src
    if any(src.count(start) != 1 for start in _QRQP_STARTS):
        return src
    fields = (
        "  casadi_int iter;\n"
        f"  /* pimpcs: the active set of the factorization in nz_v, nz_r, beta (1: active) */\n"
        f"  int pimpcs_factorized;\n  unsigned char pimpcs_active[{nz}];\n}};\n"
    )
    same = f"""/* pimpcs: whether the active set is the one last factorized in this QP (then the KKT
   matrix is too: H and A are fixed within a QP); records the set. */
static int casadi_qrqp_pimpcs_same(struct casadi_qrqp_data* d) {{
  casadi_int i, nz;
  int same;
  unsigned char a;
  nz = d->prob->qp->nz;
  if (nz > {nz}) return 0;
  same = d->pimpcs_factorized;
  for (i = 0; i < nz; ++i) {{
    a = d->lam[i] != 0;
    if (d->pimpcs_active[i] != a) same = 0;
    d->pimpcs_active[i] = a;
  }}
  d->pimpcs_factorized = 1;
  return same;
}}
"""
    factorize = (
        "  casadi_qrqp_kkt(d);\n"
        "  if (!casadi_qrqp_pimpcs_same(d)) {\n"
        "    casadi_qr(p->sp_kkt, d->nz_kkt, d->w, p->sp_v, d->nz_v, p->sp_r,\n"
        "              d->nz_r, d->beta, p->prinv, p->pc);\n"
        "  }\n"
    )
    src = src[:end] + fields + same + src[end + len(_QRQP_DATA_END) :]
    src = src.replace(_QRQP_FACTORIZE, factorize)
    for start in _QRQP_STARTS:  # a new QP, or a singular step's own QR: nothing factorized
        src = src.replace(start, start + "  d->pimpcs_factorized = 0;\n")
    return src


def generate_source(
    solver: ca.Function, check: ca.Function, reuse_factorization: bool = True
) -> str:
    """The C source of the interpreted ``solver`` (an ``nlpsol``) and ``check``
    (:func:`check_function`), one file, with the iteration count and (``reuse_factorization``)
    the factorization reuse added (module docstring)."""
    cg = ca.CodeGenerator(f"{NAME}.c", {"with_header": False})
    cg.add(solver)
    cg.add(check)
    src = _store_iterations(cg.dump())
    if reuse_factorization:
        src = _reuse_factorization(src, solver.numel_in("x0") + solver.numel_in("lbg"))
    return src


def reuses_factorization(src: str) -> bool:
    """Whether :func:`generate_source` added the factorization reuse to ``src``."""
    return "casadi_qrqp_pimpcs_same(d)" in src


def kkt_function(nlp: dict) -> ca.Function:
    """``(x, lam_g, lam_x) -> (g, grad_x L)`` of ``nlp`` (``f``, ``g`` of ``x``, no ``p``)."""
    x, f, g = nlp["x"], nlp["f"], nlp["g"]
    lam_g = type(x).sym("lam_g", g.numel())
    lam_x = type(x).sym("lam_x", x.numel())
    grad = ca.gradient(f, x) + ca.jtimes(g, x, lam_g, True) + lam_x
    return ca.Function(f"{NAME}_kkt", [x, lam_g, lam_x], [g, grad])


def check_function(kkt: ca.Function) -> ca.Function:
    """``(x, lam_g, lam_x, lbx, ubx, lbg, ubg) -> (pr_inf, du_inf, total)``: sqpmethod's
    residuals at a returned point (the largest bound violation of ``x`` and ``g``, the largest
    entry of the Lagrangian's gradient) through ``kkt``, and the sum of every entry of the
    point, its multipliers, ``g`` and the gradient, finite exactly when they all are (C's
    ``fmax`` in the maxima drops a NaN)."""
    nw, ng = kkt.numel_in(0), kkt.numel_in(1)
    x, lam_g, lam_x = ca.MX.sym("x", nw), ca.MX.sym("lam_g", ng), ca.MX.sym("lam_x", nw)
    lbx, ubx = ca.MX.sym("lbx", nw), ca.MX.sym("ubx", nw)
    lbg, ubg = ca.MX.sym("lbg", ng), ca.MX.sym("ubg", ng)
    g, grad = kkt(x, lam_g, lam_x)
    pr = ca.mmax(ca.vertcat(lbx - x, x - ubx, lbg - g, g - ubg, 0))
    du = ca.norm_inf(grad)
    total = ca.sum1(x) + ca.sum1(lam_g) + ca.sum1(lam_x) + ca.sum1(g) + ca.sum1(grad)
    return ca.Function(f"{NAME}_check", [x, lam_g, lam_x, lbx, ubx, lbg, ubg], [pr, du, total])


class _CFunction:
    """One generated CasADi function in a loaded library, with its work buffers."""

    def __init__(self, lib: ctypes.CDLL, name: str) -> None:
        work = getattr(lib, f"{name}_work")
        work.argtypes = [ctypes.POINTER(_I)] * 4
        sz = [_I() for _ in range(4)]
        if work(*[ctypes.byref(v) for v in sz]):
            raise RuntimeError(f"{name}_work failed")
        n_arg, n_res, n_iw, n_w = (int(v.value) for v in sz)
        checkout = getattr(lib, f"{name}_checkout")
        checkout.restype = ctypes.c_int
        self.mem = int(checkout())
        if self.mem < 0:
            raise RuntimeError(f"{name}_checkout: no free memory slot")
        release = getattr(lib, f"{name}_release")
        release.argtypes = [ctypes.c_int]
        weakref.finalize(self, release, self.mem)
        fn = getattr(lib, name)
        fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        fn.restype = ctypes.c_int
        self.iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self.w = np.zeros(max(n_w, 1))
        self.arg = (_P * max(n_arg, 1))()
        self.res = (_P * max(n_res, 1))()
        # the call with its arguments bound once (the buffers never move)
        self._call = lambda: fn(
            self.arg, self.res, self.iw.ctypes.data, self.w.ctypes.data, self.mem
        )

    def bind(self, args: list[np.ndarray | None], results: list[np.ndarray | None]) -> None:
        for i, a in enumerate(args):
            self.arg[i] = a.ctypes.data_as(_P) if a is not None else None
        for i, r in enumerate(results):
            self.res[i] = r.ctypes.data_as(_P) if r is not None else None

    def __call__(self) -> int:
        return int(self._call())


@dataclass
class GeneratedResult:
    x: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    success: bool
    status: str
    pr_inf: float
    du_inf: float
    iterations: int


class GeneratedSolver:
    """The generated solver of one NLP whose bounds are fixed but for its first ``n_fixed``
    variables, pinned to a value per solve (the MPC's initial state).

    Buffers are owned by the instance: the arrays of a result are overwritten by the next
    solve (copy what you keep)."""

    def __init__(
        self,
        library: str | Path,
        bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        n_fixed: int,
        max_iter: int,
    ) -> None:
        self.lib = ctypes.CDLL(str(library))
        lbx, ubx, lbg, ubg = (np.array(b, dtype=float) for b in bounds)
        nw, ng = len(lbx), len(lbg)
        self.nw, self.ng, self.n_fixed, self.max_iter = nw, ng, n_fixed, max_iter
        self.solver = _CFunction(self.lib, NAME)
        self.check = _CFunction(self.lib, f"{NAME}_check")
        z = np.zeros
        self.lbx, self.ubx, self.lbg, self.ubg = lbx, ubx, lbg, ubg
        self.x0, self.lam_x0, self.lam_g0 = z(nw), z(nw), z(ng)
        self.x, self.f, self.g, self.lam_x, self.lam_g = z(nw), z(1), z(ng), z(nw), z(ng)
        self.residuals = z(3)  # pr_inf, du_inf, the finiteness probe
        # nlpsol's scheme: (x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0)
        #               -> (x, f, g, lam_x, lam_g, lam_p)
        self.solver.bind(
            [self.x0, None, self.lbx, self.ubx, self.lbg, self.ubg, self.lam_x0, self.lam_g0],
            [self.x, self.f, self.g, self.lam_x, self.lam_g, None],
        )
        r = self.residuals
        self.check.bind(
            [self.x, self.lam_g, self.lam_x, self.lbx, self.ubx, self.lbg, self.ubg],
            [r[0:1], r[1:2], r[2:3]],
        )
        try:
            iters = (_I * SLOTS).in_dll(self.lib, f"{NAME}_iterations")
        except ValueError:  # not found: a CasADi version whose loop was not recognised
            iters = None
        self._iters = iters

    def solve(
        self,
        fixed: np.ndarray,
        x0: np.ndarray,
        lam_x0: np.ndarray | None = None,
        lam_g0: np.ndarray | None = None,
    ) -> GeneratedResult:
        """Solve from the guess ``x0`` (multipliers ``lam_x0``, ``lam_g0``; None: zeros) with the
        first ``n_fixed`` variables pinned to ``fixed``."""
        n = self.n_fixed
        self.lbx[:n] = fixed
        self.ubx[:n] = fixed
        self.x0[:] = x0
        if lam_x0 is None:
            self.lam_x0.fill(0.0)
            self.lam_g0.fill(0.0)
        else:
            self.lam_x0[:] = lam_x0
            self.lam_g0[:] = lam_g0
        iters, mem = self._iters, self.solver.mem
        if iters is not None:
            iters[mem] = -1
        rc = self.solver()
        it = -1 if iters is None else int(iters[mem])
        if rc != 0:
            return self._result(False, f"error {rc}", np.inf, np.inf, it)
        self.check()
        pr, du, total = self.residuals.tolist()
        if not math.isfinite(total):
            return self._result(False, "error: non-finite point", np.inf, np.inf, it)
        if pr < TOL and du < TOL:
            return self._result(True, "Solve_Succeeded", pr, du, it)
        status = "Maximum_Iterations_Exceeded" if it >= self.max_iter else "Not_Converged"
        return self._result(False, status, pr, du, it)

    def _result(self, ok: bool, status: str, pr: float, du: float, it: int) -> GeneratedResult:
        return GeneratedResult(self.x, self.lam_x, self.lam_g, ok, status, pr, du, it)


_BUILD_FAILED: list[str] = []  # why, once: interpreted from then on in this process


@lru_cache(maxsize=16)
def _process_library(src: str) -> Path:
    return cached_library(src, NAME, FLAGS, cache_root=None, group="expert_solvers")


def library(src: str, cache_root: str | None) -> Path | None:
    """The built solver of ``src``: from the artifact cache under ``cache_root`` or, without one,
    built once per process; None (logged once) where no compiler is present or the build fails,
    and the caller uses the interpreted solver."""
    if _BUILD_FAILED:
        return None
    try:
        c_compiler()
        if cache_root is None:
            return _process_library(src)
        return cached_library(
            src,
            NAME,
            FLAGS,
            cache_root=cache_root,
            group="expert_solvers",
            key={"casadi": ca.__version__},
        )
    except (RuntimeError, OSError) as e:  # no compiler, $CC not found, a failed build
        _BUILD_FAILED.append(str(e))
        log.warning(
            "expert.backend: the generated MPC solver could not be built (%s); using the "
            "interpreted CasADi solver (same solutions, 3-4x slower per warm solve)",
            str(e).splitlines()[0],
        )
        return None


__all__ = [
    "GeneratedSolver",
    "TOL",
    "check_function",
    "generate_source",
    "kkt_function",
    "library",
    "reuses_factorization",
]
