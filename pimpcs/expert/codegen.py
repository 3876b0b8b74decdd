"""The MPC expert's NLP solver as CasADi-generated C (issue 25, part 3).

CasADi generates the whole ``sqpmethod`` + ``qrqp`` solver of an NLP as one C file (the SQP
loop, the QP solver and the NLP's functions and derivatives as straight-line code); with it this
module generates ``<name>_kkt``, the constraints and the gradient of the Lagrangian, because the
generated solver returns no status: it stops at convergence, at ``max_iter`` or on a tiny step,
and says nothing about which. :class:`GeneratedSolver` therefore decides success itself with the
interpreted solver's own criterion, ``pr_inf < tol_pr`` and ``du_inf < tol_du`` (CasADi's
defaults, 1e-6), evaluated on the returned point and multipliers.

The C file is compiled once per (system, settings) by the system compiler and kept in the artifact
cache under ``expert_solvers/`` (keyed by the source's sha256, the compiler, the flags and the
CasADi version, verified on load) like the training kernels; without a cache root, once per
process. The library is called through ctypes with buffers allocated once per solver: no CasADi
or Python objects on the hot path, which is about a third of an interpreted solve's wall time.

Interpreted and generated solvers run the same algorithm on the same NLP with the same options;
their iterates agree to rounding (tests/test_expert_codegen.py checks stored closed-loop states).
"""

from __future__ import annotations

import ctypes
import logging
import re
import weakref
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from pimpcs.util.ccompile import c_compiler, cached_library

log = logging.getLogger(__name__)

NAME = "pimpcs_mpc"  # C symbols: pimpcs_mpc (the solver), pimpcs_mpc_kkt
# memory slots: one per live solver of a process (each NMPC checks one out, freed with it)
SLOTS = 256
FLAGS = ("-std=c99", "-O2", "-shared", "-fPIC", f"-DCASADI_MAX_NUM_THREADS={SLOTS}")
TOL = 1e-6  # sqpmethod's tol_pr and tol_du defaults: its success criterion

_P = ctypes.POINTER(ctypes.c_double)
_I = ctypes.c_longlong  # casadi_int


_END_OF_SQP = re.compile(r"\n(\s*)casadi_copy\(d_nlp\.z, \d+, d_nlp\.x\);")


def generate_source(solver: ca.Function, kkt: ca.Function) -> str:
    """The C source of the interpreted ``solver`` (an ``nlpsol``) and ``kkt``, one file.

    One line is added to CasADi's output: the SQP loop's iteration count is stored per memory
    slot in ``<NAME>_iterations`` (CasADi keeps it in a local), where the loop ends; if a CasADi
    version lays the loop out differently the count is simply not reported (-1)."""
    cg = ca.CodeGenerator(f"{NAME}.c", {"with_header": False})
    cg.add(solver)
    cg.add(kkt)
    src = cg.dump()
    m = _END_OF_SQP.search(src)
    if m is None:
        return src
    pad = m.group(1)
    store = f"\n{pad}{NAME}_iterations[mem] = iter_count;"
    src = src[: m.start()] + store + src[m.start() :]
    decl = f"CASADI_SYMBOL_EXPORT casadi_int {NAME}_iterations[CASADI_MAX_NUM_THREADS];\n"
    first_fn = src.index("static int casadi_f0(")
    # the declaration before the solver's function (the memory macros are defined above it)
    head = src.rfind("\n/*", 0, first_fn)
    head = first_fn if head < 0 else head + 1
    return src[:head] + decl + src[head:]


def kkt_function(nlp: dict) -> ca.Function:
    """``(x, lam_g, lam_x) -> (g, grad_x L)`` of ``nlp`` (``f``, ``g`` of ``x``, no ``p``)."""
    x, f, g = nlp["x"], nlp["f"], nlp["g"]
    lam_g = type(x).sym("lam_g", g.numel())
    lam_x = type(x).sym("lam_x", x.numel())
    grad = ca.gradient(f, x) + ca.jtimes(g, x, lam_g, True) + lam_x
    return ca.Function(f"{NAME}_kkt", [x, lam_g, lam_x], [g, grad])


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
        self.fn = getattr(lib, name)
        self.fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self.fn.restype = ctypes.c_int
        self.iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self.w = np.zeros(max(n_w, 1))
        self.arg = (_P * max(n_arg, 1))()
        self.res = (_P * max(n_res, 1))()

    def bind(self, args: list[np.ndarray | None], results: list[np.ndarray | None]) -> None:
        for i, a in enumerate(args):
            self.arg[i] = a.ctypes.data_as(_P) if a is not None else None
        for i, r in enumerate(results):
            self.res[i] = r.ctypes.data_as(_P) if r is not None else None

    def __call__(self) -> int:
        return int(self.fn(self.arg, self.res, self.iw.ctypes.data, self.w.ctypes.data, self.mem))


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
    """The generated solver of one NLP, called like the interpreted one (bounds per call).

    Buffers are owned by the instance: the arrays of a result are overwritten by the next
    solve (copy what you keep)."""

    def __init__(self, library: str | Path, nw: int, ng: int, max_iter: int) -> None:
        self.lib = ctypes.CDLL(str(library))
        self.nw, self.ng, self.max_iter = nw, ng, max_iter
        self.solver = _CFunction(self.lib, NAME)
        self.kkt = _CFunction(self.lib, f"{NAME}_kkt")
        z = np.zeros
        self.x0, self.lbx, self.ubx = z(nw), z(nw), z(nw)
        self.lbg, self.ubg, self.lam_x0, self.lam_g0 = z(ng), z(ng), z(nw), z(ng)
        self.x, self.f, self.g, self.lam_x, self.lam_g = z(nw), z(1), z(ng), z(nw), z(ng)
        self.g_kkt, self.grad = z(ng), z(nw)
        # nlpsol's scheme: (x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0)
        #               -> (x, f, g, lam_x, lam_g, lam_p)
        self.solver.bind(
            [self.x0, None, self.lbx, self.ubx, self.lbg, self.ubg, self.lam_x0, self.lam_g0],
            [self.x, self.f, self.g, self.lam_x, self.lam_g, None],
        )
        self.kkt.bind([self.x, self.lam_g, self.lam_x], [self.g_kkt, self.grad])
        try:
            iters = (_I * SLOTS).in_dll(self.lib, f"{NAME}_iterations")
        except ValueError:  # not found: a CasADi version whose loop was not recognised
            iters = None
        self._iters = iters

    def __call__(
        self,
        x0: np.ndarray,
        lbx: np.ndarray,
        ubx: np.ndarray,
        lbg: np.ndarray,
        ubg: np.ndarray,
        lam_x0: np.ndarray | None = None,
        lam_g0: np.ndarray | None = None,
    ) -> GeneratedResult:
        self.x0[:], self.lbx[:], self.ubx[:] = x0, lbx, ubx
        self.lbg[:], self.ubg[:] = lbg, ubg
        self.lam_x0[:] = 0.0 if lam_x0 is None else lam_x0
        self.lam_g0[:] = 0.0 if lam_g0 is None else lam_g0
        if self._iters is not None:
            self._iters[self.solver.mem] = -1
        rc = self.solver()
        it = -1 if self._iters is None else int(self._iters[self.solver.mem])
        if rc != 0 or not np.all(np.isfinite(self.x)):
            bad = f"error {rc}"
            return GeneratedResult(self.x, self.lam_x, self.lam_g, False, bad, np.inf, np.inf, it)
        self.kkt()
        pr = max(
            _viol(self.x, self.lbx, self.ubx),
            _viol(self.g_kkt, self.lbg, self.ubg),
        )
        du = float(np.max(np.abs(self.grad))) if self.nw else 0.0
        ok = bool(pr < TOL and du < TOL)
        status = "Solve_Succeeded" if ok else "Not_Converged"
        if not ok and it >= self.max_iter:
            status = "Maximum_Iterations_Exceeded"
        return GeneratedResult(self.x, self.lam_x, self.lam_g, ok, status, pr, du, it)


def _viol(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    if not len(v):
        return 0.0
    return float(max(np.max(lo - v), np.max(v - hi), 0.0))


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
            "interpreted CasADi solver (same solutions, 2-2.5x slower per solve)",
            str(e).splitlines()[0],
        )
        return None


__all__ = ["GeneratedSolver", "TOL", "generate_source", "kkt_function", "library"]
