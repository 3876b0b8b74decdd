"""The expert's MPC as a deployable C fallback of the safety filter.

With the safety filter configured, the export writes beside ``filter_check.c``

* ``mpc_expert.c``: CasADi's generated C of the expert's ``sqpmethod`` + ``qrqp`` solver and its
  success check, with the iteration count and the reused factorization, exactly as
  :func:`pimpcs.expert.codegen.generate_source` produces it for the run's expert settings (the
  file :class:`~pimpcs.expert.codegen.GeneratedSolver` builds);
* ``mpc_fallback.h`` + ``mpc_fallback.c``: a small hand-written API around it, so that a
  firmware user needs nothing of CasADi's calling convention::

      <prefix>_mpc_state m;                           /* the plan and multipliers */
      void <prefix>_mpc_reset(<prefix>_mpc_state *m); /* the next solve starts cold */
      int <prefix>_mpc_solve(<prefix>_mpc_state *m, const double *y, double *u_c);
      int <prefix>_mpc_rule(const <prefix>_mpc_state *m, double *u_c);

``<prefix>_mpc_solve`` is :meth:`pimpcs.expert.NMPC.solve` as the safety filter's fallback runs
it (no ipopt retry): the NLP of :func:`pimpcs.expert.mpc._nlp` with ``x0`` fixed to the measured
state ``y``, warm-started from the previous converged plan shifted one stage with its
multipliers (unshifted), cold otherwise (``x_k = y``, ``v_k = clip(u_e + K y)``, multipliers
0); success is :class:`~pimpcs.expert.codegen.GeneratedSolver`'s criterion, ``pr_inf < 1e-6``
and ``du_inf < 1e-6`` at the returned point and multipliers, and every entry finite, by
the generated check function (``pimpcs_mpc_check``) the Python solver calls. It returns 1 with
``u_c = v_0 - u_e - K y``; on a failed solve it returns 0, forgets the plan (the next solve
starts cold; a failed plan never becomes a warm start) and writes the filter's rule into
``u_c`` (:meth:`pimpcs.evaluation.safety.SafetyFilter._fallback`): the previous plan's next
correction ``v_1 - u_e - K x_1`` where this solve was warm-started from it, else ``u_c = 0``.
``<prefix>_mpc_rule`` is that rule alone. Bounds, sizes, ``u_e``, ``K`` and the tolerances are
literals; no heap. The solver's work arrays are static in ``mpc_fallback.c`` and CasADi's
memory slot is global, so one solve runs at a time.

The prefix is the controller's C name less ``_controller`` (``pimpcs``), like the filter's;
the generated solver keeps its own names (``pimpcs_mpc``, ``pimpcs_mpc_check``).
"""

from __future__ import annotations

import ctypes
import logging
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from pimpcs.deploy.c_source import C_NAME, c_base, c_literal, c_template, c_vector, macro_prefix
from pimpcs.expert import codegen
from pimpcs.expert.mpc import MPCSettings, _compiled

log = logging.getLogger(__name__)

FILES = ("mpc_expert.c", "mpc_fallback.c", "mpc_fallback.h")
# the build of the whole filtered loop: the filter's line plus the two MPC files
BUILD = "cc -std=c99 -O2 -ffp-contract=off main.c filter_check.c mpc_fallback.c mpc_expert.c -lm"
LAYOUT = "x0, v0, x1, v1, ..., xN (v_k: the input applied over period k)"


@dataclass(frozen=True)
class MPCCNames:
    """The C names of the MPC fallback, from the controller's C name (default
    ``pimpcs_controller``: ``pimpcs_mpc_state``, ``pimpcs_mpc_reset``, ``pimpcs_mpc_solve``,
    ``pimpcs_mpc_rule``, macros ``PIMPCS_MPC_*``)."""

    state: str  # the struct type: the plan, its multipliers, flags, the last solve's residuals
    reset: str  # void <reset>(state *m): the next solve starts cold
    solve: str  # int <solve>(state *m, const double *y, double *u_c): 1 converged, 0 failed
    rule: str  # int <rule>(const state *m, double *u_c): 1 previous plan's correction, 0 zero
    macro: str  # <macro>_NX, _NU, _HORIZON, _NW, _NG, _MAX_ITER, _TOL

    @classmethod
    def of(cls, name: str = C_NAME) -> MPCCNames:
        mpc = f"{c_base(name)}_mpc"
        return cls(
            f"{mpc}_state",
            f"{mpc}_reset",
            f"{mpc}_solve",
            f"{mpc}_rule",
            f"{macro_prefix(name)}_MPC",
        )


def fallback_settings(system: Any, mpc: MPCSettings) -> MPCSettings:
    """The expert settings the C fallback bakes in: ``mpc`` for ``system`` with the generated
    ``sqpmethod`` solver (the only one CasADi generates as C) and no fallback solver (the
    safety filter's fallback never retries with ipopt)."""
    expert_settings = mpc.for_system(system)
    if expert_settings.solver != "sqpmethod":
        log.warning(
            "expert.solver=%s: the C fallback is the sqpmethod solver of the same NLP (CasADi "
            "generates no other as C)",
            expert_settings.solver,
        )
    if expert_settings.estimates:
        log.warning(
            "expert.disturbance_model=%s, expert.delay=%d: the C fallback is the nominal MPC "
            "(no disturbance observer or delay predictor in C)",
            expert_settings.disturbance_model,
            expert_settings.delay,
        )
    return replace(
        expert_settings,
        solver="sqpmethod",
        fallback=None,
        backend="generated",
        disturbance_model=False,
        delay=0,
    )


def _work_sizes(src: str, fn: str) -> tuple[int, int, int, int]:
    """``(arg, res, iw, w)`` as ``<fn>_work`` in the generated source declares them."""
    m = re.search(
        rf"int {fn}_work\(.*?sz_arg = (\d+);.*?sz_res = (\d+);.*?sz_iw = (\d+);.*?sz_w = (\d+);",
        src,
        re.S,
    )
    if m is None:
        raise RuntimeError(f"{fn}_work not found in the generated source")
    return tuple(int(v) for v in m.groups())  # type: ignore[return-value]


def _casadi_int(src: str) -> str:
    m = re.search(r"#define casadi_int (.+)", src)
    return m.group(1).strip() if m else "long long int"


def _check_names(n: MPCCNames, src: str) -> None:
    """No name of the API may be a symbol of the generated file (its internal symbols are
    ``pimpcs_mpc_<id>`` for every ``CASADI_PREFIX(<id>)``)."""
    internal = {f"{codegen.NAME}_{i}" for i in re.findall(r"CASADI_PREFIX\((\w+)\)", src)}
    for name in (n.state, n.reset, n.solve, n.rule):
        if name in internal or re.search(rf"\b{name}\b", src):
            raise ValueError(f"the C name {name!r} is a symbol of the generated solver")


def _sources(
    system: Any, expert_settings: MPCSettings, name: str
) -> tuple[str, str, str, dict[str, int]]:
    """(mpc_expert.c, mpc_fallback.h, mpc_fallback.c, sizes) of ``expert_settings`` (the
    fallback settings): CasADi's generated solver and the templates ``c/mpc_fallback.h`` /
    ``.c`` filled in."""
    lbg, _, nw, lbx, ubx, _, src = _compiled(system, expert_settings)
    if src is None:  # not reached with fallback_settings
        raise ValueError("the C fallback needs the generated sqpmethod solver")
    n = MPCCNames.of(name)
    _check_names(n, src)
    M, S = n.macro, codegen.NAME
    nx, nu, N, ng = int(system.nx), int(system.nu), int(expert_settings.horizon), len(lbg)
    if nw != N * (nx + nu) + nx:
        raise RuntimeError(f"unexpected NLP size {nw} for horizon {N}")
    sizes = {"nx": nx, "nu": nu, "horizon": N, "nw": int(nw), "ng": ng}
    common = dict(
        M=M, S=S, casadi=ca.__version__, system=system.name, state=n.state, reset=n.reset,
        solve=n.solve, rule=n.rule, nx=nx, nu=nu,
    )  # fmt: skip
    header = c_template("mpc_fallback.h").substitute(
        common, N=N, nw=nw, ng=ng, max_iter=expert_settings.max_iter, tol=c_literal(codegen.TOL),
        layout=LAYOUT, guard=f"{M}_FALLBACK_H", settings=_settings_comment(system, expert_settings),
    )  # fmt: skip
    parts = _solver_parts(system, src, N, lbx, ubx, M)
    c = c_template("mpc_fallback.c").substitute(common, **parts)
    return src, header, c, sizes


def _settings_comment(system: Any, expert_settings: MPCSettings) -> str:
    """The expert settings baked into the solver, as the header's comment says them."""
    e = expert_settings
    return (
        f"horizon {e.horizon} periods of {system.dt_c!r} s, max_iter {e.max_iter}, q "
        f"{list(e.q)!r},\n * r {list(e.r)!r}, terminal_lqr {e.terminal_lqr}, state_constraints "
        f"{e.state_constraints}, constraint_margin {e.constraint_margin!r}"
    )


def _solver_parts(
    system: Any, src: str, N: int, lbx: np.ndarray, ubx: np.ndarray, M: str
) -> dict[str, Any]:
    """``mpc_fallback.c``'s placeholders that depend on the generated solver and the system:
    the work sizes, the iteration counter where the solver has one, the bounds, ``u_e``, ``K``."""
    S = codegen.NAME
    nx, nu = int(system.nx), int(system.nu)
    work = [max(a, b, 1) for a, b in zip(_work_sizes(src, S), _work_sizes(src, f"{S}_check"))]
    iters = f"{S}_iterations[" in src  # the SQP loop's count, where generate_source found it
    K = np.asarray(system.K, dtype=float).reshape(nu, nx)
    u_e = np.asarray(system.u_e, dtype=float).reshape(nu)
    return dict(
        cint=_casadi_int(src),
        sz_arg=work[0], sz_res=work[1], sz_iw=work[2], sz_w=work[3],
        nx_nu=nx + nu,
        it_decl=(
            f"extern casadi_int {S}_iterations[]; /* the SQP loop's count per memory slot */\n"
            if iters
            else ""
        ),
        it_read=f"m->iterations = (long){S}_iterations[mem];" if iters else "m->iterations = -1;",
        it_set=f"{S}_iterations[mem] = -1;\n    " if iters else "",
        lbx_bounds=_bounds("LBX", lbx, nx, nu, N, M),
        ubx_bounds=_bounds("UBX", ubx, nx, nu, N, M),
        u_e=c_vector(u_e),
        k_rows=",\n".join("    " + c_vector(row) for row in K),
    )  # fmt: skip


def _bounds(cname: str, a: np.ndarray, nx: int, nu: int, N: int, M: str) -> str:
    """A variable bound as a C array, one line per stage of the plan."""
    rows = []
    for k in range(N + 1):
        i = k * (nx + nu)
        j = i + (nx + nu if k < N else nx)
        what = "x_0 (replaced by y)" if k == 0 else f"x_{k}"
        what += f", v_{k}" if k < N else " (terminal)"
        rows.append(f"    {', '.join(c_literal(v) for v in a[i:j])}, /* {what} */")
    body = "\n".join(rows)
    return f"static const double {cname}[{M}_NW] = {{\n{body}\n}};\n"


def export_mpc_c(
    system: Any,
    mpc: MPCSettings,
    out_dir: str | os.PathLike[str],
    name: str = C_NAME,
) -> tuple[Path, Path, Path]:
    """Write ``mpc_expert.c`` (CasADi's generated solver of the expert's NLP, as
    :func:`pimpcs.expert.codegen.generate_source` writes it), ``mpc_fallback.h`` and
    ``mpc_fallback.c`` (the API, module doc) for ``system`` and the expert settings ``mpc``
    (:func:`fallback_settings`); no compiler is needed. Returns the paths ``(mpc_expert.c,
    mpc_fallback.h, mpc_fallback.c)``."""
    expert_settings = fallback_settings(system, mpc)
    src, header, c, _ = _sources(system, expert_settings, name)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = tuple(out / f for f in FILES)
    for p, text in zip(paths, (src, c, header)):
        p.write_text(text)
    return paths[0], paths[2], paths[1]


def mpc_manifest(system: Any, mpc: MPCSettings, name: str = C_NAME) -> dict[str, Any]:
    """``system.json``'s ``mpc_fallback``: the files, the C API, the sizes, the layout, the
    expert settings and the success criterion baked into the C fallback, and its build."""
    expert_settings = fallback_settings(system, mpc)
    n = MPCCNames.of(name)
    sizes = _sources(system, expert_settings, name)[-1]
    return {
        "files": list(FILES),
        "api": {
            "state": f"{n.state} (struct: w[{n.macro}_NW], lam_x, lam_g, pr_inf, du_inf, "
            "iterations, warm, rule_plan)",
            "reset": f"void {n.reset}({n.state} *m)",
            "reset_does": "forget the plan: the next solve starts cold (call it before the first "
            "solve and at every period the MPC does not act)",
            "solve": f"int {n.solve}({n.state} *m, const double *y, double *u_c)",
            "solve_returns": (
                "1: converged, u_c = the MPC's first correction v_0 - u_e - K y, the plan the next "
                "solve's warm start; 0: failed (or y not finite), the plan forgotten, u_c = the "
                "rule's correction"
            ),
            "rule": f"int {n.rule}(const {n.state} *m, double *u_c)",
            "rule_returns": (
                "1: u_c = the previous plan's correction for this period (v_1 - u_e - K x_1) where "
                "the failed solve was warm-started from it; 0: u_c = 0 (u = u_e + K y)"
            ),
            "solver": f"{codegen.NAME}: CasADi's generated sqpmethod + qrqp (nlpsol scheme), "
            f"{codegen.NAME}_check: (x, lam_g, lam_x, lbx, ubx, lbg, ubg) -> (pr_inf, du_inf, "
            "the sum of every entry)",
        },
        "sizes": sizes,
        "layout": LAYOUT,
        "settings": {
            "solver": "sqpmethod",
            "run_solver": mpc.solver,
            "horizon": int(expert_settings.horizon),
            "q": list(expert_settings.q),
            "r": list(expert_settings.r),
            "terminal_lqr": bool(expert_settings.terminal_lqr),
            "state_constraints": bool(expert_settings.state_constraints),
            "constraint_margin": float(expert_settings.constraint_margin),
            "max_iter": int(expert_settings.max_iter),
        },
        "success": {"pr_inf_below": codegen.TOL, "du_inf_below": codegen.TOL},
        "casadi": ca.__version__,
        "control_law": "u = clip(u_e + K @ y + u_c, u_lower, u_upper)",
        "build": BUILD,
    }


class CMPC:
    """The compiled ``mpc_fallback.c`` + ``mpc_expert.c`` (one shared library) through ctypes,
    with one state: :meth:`reset`, :meth:`solve` ``(y) -> (converged, u_c)``, :meth:`rule`;
    ``state`` is the C struct (``w``, ``lam_x``, ``lam_g``, ``pr_inf``, ``du_inf``,
    ``iterations``, ``warm``, ``rule_plan``). Sizes: ``system.json``'s ``mpc_fallback.sizes``."""

    def __init__(
        self, so_path: str | os.PathLike[str], nx: int, nu: int, nw: int, name: str = C_NAME
    ) -> None:
        n = MPCCNames.of(name)
        self.nx, self.nu, self.nw = nx, nu, nw
        ng = (nw - nx) // (nx + nu) * nx  # the dynamics: nx per stage
        self.lib = ctypes.CDLL(str(Path(so_path).resolve()))

        class State(ctypes.Structure):
            _fields_ = [
                ("w", ctypes.c_double * nw),
                ("lam_x", ctypes.c_double * nw),
                ("lam_g", ctypes.c_double * ng),
                ("pr_inf", ctypes.c_double),
                ("du_inf", ctypes.c_double),
                ("iterations", ctypes.c_long),
                ("warm", ctypes.c_int),
                ("rule_plan", ctypes.c_int),
            ]

        self.state = State()
        ptr = ctypes.POINTER(State)
        self._reset = getattr(self.lib, n.reset)
        self._reset.argtypes, self._reset.restype = [ptr], None
        self._solve = getattr(self.lib, n.solve)
        self._solve.argtypes = [ptr, ctypes.c_void_p, ctypes.c_void_p]
        self._solve.restype = ctypes.c_int
        self._rule = getattr(self.lib, n.rule)
        self._rule.argtypes, self._rule.restype = [ptr, ctypes.c_void_p], ctypes.c_int
        self._y, self._u = np.zeros(nx), np.zeros(nu)
        self.reset()

    def reset(self) -> None:
        self._reset(ctypes.byref(self.state))

    def solve(self, y: np.ndarray) -> tuple[bool, np.ndarray]:
        self._y[:] = np.asarray(y, dtype=float).reshape(self.nx)
        ok = self._solve(ctypes.byref(self.state), self._y.ctypes.data, self._u.ctypes.data)
        return ok == 1, self._u.copy()

    def rule(self) -> tuple[bool, np.ndarray]:
        ok = self._rule(ctypes.byref(self.state), self._u.ctypes.data)
        return ok == 1, self._u.copy()

    @property
    def plan(self) -> np.ndarray:
        return np.array(self.state.w)


__all__ = [
    "BUILD",
    "CMPC",
    "FILES",
    "MPCCNames",
    "export_mpc_c",
    "fallback_settings",
    "mpc_manifest",
]
