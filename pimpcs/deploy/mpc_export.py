"""The expert's MPC as a deployable C fallback of the safety filter (issue 25, item 4).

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

import numpy as np

from pimpcs.expert import codegen
from pimpcs.expert.mpc import MPCSettings, _compiled

log = logging.getLogger(__name__)

C_NAME = "pimpcs_controller"  # the controller's default C name (pimpcs.deploy.export.C_NAME)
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
        if not name.isidentifier() or not name.isascii():
            raise ValueError(f"C function name must be an identifier, got {name!r}")
        base = name.removesuffix("_controller") or name
        up = name.upper().removesuffix("_CONTROLLER") or name.upper()
        mpc = f"{base}_mpc"
        return cls(f"{mpc}_state", f"{mpc}_reset", f"{mpc}_solve", f"{mpc}_rule", f"{up}_MPC")


def fallback_settings(system: Any, mpc: MPCSettings) -> MPCSettings:
    """The expert settings the C fallback bakes in: ``mpc`` for ``system`` with the generated
    ``sqpmethod`` solver (the only one CasADi generates as C) and no fallback solver (the
    safety filter's fallback never retries with ipopt)."""
    st = mpc.for_system(system)
    if st.solver != "sqpmethod":
        log.warning(
            "expert.solver=%s: the C fallback is the sqpmethod solver of the same NLP (CasADi "
            "generates no other as C)",
            st.solver,
        )
    if st.estimates:
        log.warning(
            "expert.disturbance_model=%s, expert.delay=%d: the C fallback is the nominal MPC "
            "(no disturbance observer or delay predictor in C)",
            st.disturbance_model,
            st.delay,
        )
    return replace(
        st,
        solver="sqpmethod",
        fallback=None,
        backend="generated",
        disturbance_model=False,
        delay=0,
    )


def _lit(v: float) -> str:
    """A C double literal that parses back to exactly ``v``; infinities as ``INFINITY``."""
    if np.isinf(v):
        return "INFINITY" if v > 0 else "-INFINITY"
    s = repr(float(v))  # the shortest decimal that parses back to v
    return s if any(c in s for c in ".en") else s + ".0"


def _vec(a: np.ndarray) -> str:
    return "{" + ", ".join(_lit(x) for x in np.asarray(a, dtype=float).ravel()) + "}"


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


def _sources(system: Any, st: MPCSettings, name: str) -> tuple[str, str, str, dict[str, int]]:
    """(mpc_expert.c, mpc_fallback.h, mpc_fallback.c, sizes) of ``st`` (fallback settings)."""
    import casadi as ca

    lbg, _, nw, lbx, ubx, _, src = _compiled(system, st)
    if src is None:  # not reached with fallback_settings
        raise ValueError("the C fallback needs the generated sqpmethod solver")
    n = MPCCNames.of(name)
    _check_names(n, src)
    M, S = n.macro, codegen.NAME
    nx, nu, N, ng = int(system.nx), int(system.nu), int(st.horizon), len(lbg)
    if nw != N * (nx + nu) + nx:
        raise RuntimeError(f"unexpected NLP size {nw} for horizon {N}")
    sizes = {"nx": nx, "nu": nu, "horizon": N, "nw": int(nw), "ng": ng}
    work = [max(a, b, 1) for a, b in zip(_work_sizes(src, S), _work_sizes(src, f"{S}_check"))]
    iters = f"{S}_iterations[" in src  # the SQP loop's count, where generate_source found it
    cint = _casadi_int(src)
    tol = _lit(codegen.TOL)
    K = np.asarray(system.K, dtype=float).reshape(nu, nx)
    u_e = np.asarray(system.u_e, dtype=float).reshape(nu)
    st_desc = (
        f"horizon {N} periods of {system.dt_c!r} s, max_iter {st.max_iter}, q {list(st.q)!r},"
        f"\n * r {list(st.r)!r}, terminal_lqr {st.terminal_lqr}, state_constraints "
        f"{st.state_constraints}, constraint_margin {st.constraint_margin!r}"
    )
    header = f"""/* The expert's MPC for {system.name} as the safety filter's fallback, generated by
 * pimpcs.deploy.mpc_export.export_mpc_c: an API around CasADi {ca.__version__}'s generated
 * sqpmethod + qrqp solver in mpc_expert.c ({S}, {S}_check), the expert's NLP baked in:
 * {st_desc}.
 * Variables {LAYOUT};
 * x0 is fixed to the measured state y. Converged: pr_inf < {tol} and du_inf < {tol} at the
 * returned point and multipliers (CasADi's tol_pr and tol_du), all finite, from {S}_check.
 *
 * C99, link with mpc_expert.c and -lm; no heap. Not reentrant: the solver's work arrays are
 * static in mpc_fallback.c and CasADi's memory slot is global: one solve at a time.
 *
 *     static {n.state} m;  (the plan and multipliers)
 *     {n.reset}(&m);
 *     each period the filter rejects the network's proposal:
 *         if (!{n.solve}(&m, y, u_c)) {{ count it; u_c holds the rule's correction }}
 *     each period the network acts: {n.reset}(&m); (the next solve starts cold)
 */
"""
    guard = f"{M}_FALLBACK_H"
    header += f"""#ifndef {guard}
#define {guard}

#define {M}_NX {nx} /* state dimension */
#define {M}_NU {nu} /* correction dimension */
#define {M}_HORIZON {N} /* stages of the plan */
#define {M}_NW {nw} /* the plan's variables: {LAYOUT} */
#define {M}_NG {ng} /* its constraints: the dynamics, x_(k+1) = RK4 step of (x_k, v_k) */
#define {M}_MAX_ITER {st.max_iter} /* SQP iterations of one solve, at most */
#define {M}_TOL {tol} /* pr_inf and du_inf below it: converged */

#ifdef __cplusplus
extern "C" {{
#endif

typedef struct {{
    double w[{M}_NW]; /* the last converged plan (the warm start; the rule's previous plan) */
    double lam_x[{M}_NW]; /* its multipliers of the variable bounds */
    double lam_g[{M}_NG]; /* and of the dynamics */
    double pr_inf, du_inf; /* the last solve's residuals (INFINITY where it stopped early) */
    long iterations; /* the last solve's SQP iterations (-1: not reported) */
    int warm; /* 1: w is the last solve's converged plan, the next solve starts from it */
    int rule_plan; /* 1: the last solve failed after a warm start: the rule uses w */
}} {n.state};

/* Forget the plan: the next solve starts cold (x_k = y, v_k = clip(u_e + K y), multipliers 0).
   Call it once before the first solve and at every period the MPC does not act. */
void {n.reset}({n.state} *m);

/* The MPC at the measured state y[0..{M}_NX-1]: 1 if the solve converged, u_c[0..{M}_NU-1] =
   its first correction v_0 - u_e - K y (apply u = clip(u_e + K y + u_c, u_lower, u_upper)),
   and the plan becomes the next solve's warm start (shifted one stage); 0 if it failed (or y is
   not finite): the plan is forgotten and u_c = the rule's correction ({n.rule}). */
int {n.solve}({n.state} *m, const double *y, double *u_c);

/* The safety filter's rule after a failed solve: 1 and u_c = the previous plan's correction for
   this period (v_1 - u_e - K x_1 of w) where the failed solve was warm-started from it; else 0
   and u_c = 0 (u = u_e + K y, the stabilizer alone). */
int {n.rule}(const {n.state} *m, double *u_c);

#ifdef __cplusplus
}}
#endif

#endif /* {guard} */
"""
    stages = []
    for k in range(N + 1):
        i = k * (nx + nu)
        j = i + (nx + nu if k < N else nx)
        stages.append((k, i, j))

    def bounds(cname: str, a: np.ndarray) -> str:
        rows = []
        for k, i, j in stages:
            what = "x_0 (replaced by y)" if k == 0 else f"x_{k}"
            what += f", v_{k}" if k < N else " (terminal)"
            rows.append(f"    {', '.join(_lit(v) for v in a[i:j])}, /* {what} */")
        body = "\n".join(rows)
        return f"static const double {cname}[{M}_NW] = {{\n{body}\n}};\n"

    k_rows = ",\n".join("    " + _vec(row) for row in K)
    it_decl = (
        f"extern casadi_int {S}_iterations[]; /* the SQP loop's count per memory slot */\n"
        if iters
        else ""
    )
    it_read = f"m->iterations = (long){S}_iterations[mem];" if iters else "m->iterations = -1;"
    it_set = f"{S}_iterations[mem] = -1;\n    " if iters else ""
    nx_nu = nx + nu
    c = f"""/* Generated by pimpcs.deploy.mpc_export.export_mpc_c: the API of mpc_fallback.h around
 * CasADi {ca.__version__}'s solver in mpc_expert.c, for {system.name}. Do not edit. */
#include <math.h>

#include "mpc_fallback.h"

#ifndef casadi_int
#define casadi_int {cint} /* mpc_expert.c's; define it alike for both files to change it */
#endif

/* mpc_expert.c: nlpsol's scheme (x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0)
   -> (x, f, g, lam_x, lam_g, lam_p), and the success check (x, lam_g, lam_x, lbx, ubx, lbg,
   ubg) -> (pr_inf, du_inf, the sum of every entry: finite exactly when they all are) */
int {S}(const double **arg, double **res, casadi_int *iw, double *w, int mem);
int {S}_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w);
int {S}_checkout(void);
void {S}_release(int mem);
int {S}_check(const double **arg, double **res, casadi_int *iw, double *w, int mem);
{it_decl}
/* the work sizes mpc_expert.c declares (the larger of the solver's and the check's) */
#define SZ_ARG {work[0]}
#define SZ_RES {work[1]}
#define SZ_IW {work[2]}
#define SZ_W {work[3]}
#define STAGE {nx_nu} /* a stage's variables: x_k then v_k */

/* the NLP's variable bounds, stage by stage: the input limits on v_k, the state constraints
   tightened by constraint_margin on x_1..x_N; x_0's are the measured state */
{bounds("LBX", lbx)}{bounds("UBX", ubx)}
static const double U_E[{M}_NU] = {_vec(u_e)}; /* the equilibrium input */
static const double K[{M}_NU][{M}_NX] = {{
{k_rows}
}}; /* the fixed stabilizer: u = u_e + K y + u_c */
static const double ZERO_G[{M}_NG] = {{0.0}}; /* lbg = ubg = 0: the dynamics */

/* scratch: one solve at a time */
static casadi_int iw[SZ_IW];
static double work[SZ_W];
static double x0[{M}_NW], lbx[{M}_NW], ubx[{M}_NW], x[{M}_NW], lam_x[{M}_NW];
static double lam_g[{M}_NG];

/* u_c = v - u_e - K s */
static void correction(const double *v, const double *s, double *u_c)
{{
    int i, j;
    for (i = 0; i < {M}_NU; ++i) {{
        double ks = 0.0;
        for (j = 0; j < {M}_NX; ++j) {{
            ks += K[i][j] * s[j];
        }}
        u_c[i] = (v[i] - U_E[i]) - ks;
    }}
}}

void {n.reset}({n.state} *m)
{{
    m->warm = 0;
    m->rule_plan = 0;
    m->iterations = -1;
    m->pr_inf = INFINITY;
    m->du_inf = INFINITY;
}}

int {n.rule}(const {n.state} *m, double *u_c)
{{
    int i;
    if (m->rule_plan) {{
        correction(m->w + STAGE + {M}_NX, m->w + STAGE, u_c); /* stage 1: v_1 at x_1 */
        return 1;
    }}
    for (i = 0; i < {M}_NU; ++i) {{
        u_c[i] = 0.0;
    }}
    return 0;
}}

int {n.solve}({n.state} *m, const double *y, double *u_c)
{{
    const double *arg[SZ_ARG];
    double *res[SZ_RES];
    casadi_int sz[4];
    double pr, du, total;
    int i, k, mem, rc;
    const int was_warm = m->warm;

    m->iterations = -1;
    m->pr_inf = INFINITY;
    m->du_inf = INFINITY;
    for (i = 0; i < {M}_NX; ++i) {{
        if (!isfinite(y[i])) {{
            goto failed;
        }}
    }}
    if ({S}_work(&sz[0], &sz[1], &sz[2], &sz[3]) || sz[0] > SZ_ARG || sz[1] > SZ_RES
        || sz[2] > SZ_IW || sz[3] > SZ_W) {{
        goto failed; /* not the mpc_expert.c this file was generated with */
    }}
    /* the initial guess: the previous plan shifted one stage (its last stage kept), or x_k = y
       and v_k = clip(u_e + K y, u_lower, u_upper) */
    if (was_warm) {{
        for (i = 0; i < {M}_NW - STAGE; ++i) {{
            x0[i] = m->w[i + STAGE];
        }}
        for (i = {M}_NW - STAGE; i < {M}_NW; ++i) {{
            x0[i] = m->w[i];
        }}
    }} else {{
        double v[{M}_NU];
        int j;
        for (i = 0; i < {M}_NU; ++i) {{
            double ky = 0.0;
            for (j = 0; j < {M}_NX; ++j) {{
                ky += K[i][j] * y[j];
            }}
            v[i] = U_E[i] + ky;
            v[i] = v[i] < LBX[{M}_NX + i] ? LBX[{M}_NX + i] : v[i];
            v[i] = v[i] > UBX[{M}_NX + i] ? UBX[{M}_NX + i] : v[i];
        }}
        for (k = 0; k <= {M}_HORIZON; ++k) {{
            for (i = 0; i < {M}_NX; ++i) {{
                x0[k * STAGE + i] = y[i];
            }}
            for (i = 0; k < {M}_HORIZON && i < {M}_NU; ++i) {{
                x0[k * STAGE + {M}_NX + i] = v[i];
            }}
        }}
    }}
    for (i = 0; i < {M}_NW; ++i) {{
        lbx[i] = LBX[i];
        ubx[i] = UBX[i];
    }}
    for (i = 0; i < {M}_NX; ++i) {{
        x0[i] = lbx[i] = ubx[i] = y[i];
    }}
    for (i = 0; i < SZ_ARG; ++i) {{
        arg[i] = 0;
    }}
    for (i = 0; i < SZ_RES; ++i) {{
        res[i] = 0;
    }}
    arg[0] = x0;
    arg[2] = lbx;
    arg[3] = ubx;
    arg[4] = ZERO_G;
    arg[5] = ZERO_G;
    arg[6] = was_warm ? m->lam_x : 0; /* null: 0, a cold start's multipliers */
    arg[7] = was_warm ? m->lam_g : 0;
    res[0] = x;
    res[3] = lam_x;
    res[4] = lam_g;
    mem = {S}_checkout();
    if (mem < 0) {{
        goto failed;
    }}
    {it_set}rc = {S}(arg, res, iw, work, mem);
    {it_read}
    {S}_release(mem);
    if (rc != 0) {{
        goto failed;
    }}
    /* the success criterion: the residuals at the returned point and multipliers */
    for (i = 0; i < SZ_ARG; ++i) {{
        arg[i] = 0;
    }}
    for (i = 0; i < SZ_RES; ++i) {{
        res[i] = 0;
    }}
    arg[0] = x;
    arg[1] = lam_g;
    arg[2] = lam_x;
    arg[3] = lbx;
    arg[4] = ubx;
    arg[5] = ZERO_G;
    arg[6] = ZERO_G;
    res[0] = &pr;
    res[1] = &du;
    res[2] = &total;
    if ({S}_check(arg, res, iw, work, 0) != 0 || !isfinite(total)) {{
        goto failed;
    }}
    m->pr_inf = pr;
    m->du_inf = du;
    if (!(pr < {M}_TOL && du < {M}_TOL)) {{
        goto failed;
    }}
    for (i = 0; i < {M}_NW; ++i) {{
        m->w[i] = x[i];
        m->lam_x[i] = lam_x[i];
    }}
    for (i = 0; i < {M}_NG; ++i) {{
        m->lam_g[i] = lam_g[i];
    }}
    m->warm = 1;
    m->rule_plan = 0;
    correction(m->w + {M}_NX, y, u_c); /* v_0 - u_e - K y */
    return 1;

failed: /* never a warm start; the rule's plan is the previous one where it was recent */
    m->warm = 0;
    m->rule_plan = was_warm;
    {n.rule}(m, u_c);
    return 0;
}}
"""
    return src, header, c, sizes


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
    st = fallback_settings(system, mpc)
    src, header, c, _ = _sources(system, st, name)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = tuple(out / f for f in FILES)
    for p, text in zip(paths, (src, c, header)):
        p.write_text(text)
    return paths[0], paths[2], paths[1]


def mpc_manifest(system: Any, mpc: MPCSettings, name: str = C_NAME) -> dict[str, Any]:
    """``system.json``'s ``mpc_fallback``: the files, the C API, the sizes, the layout, the
    expert settings and the success criterion baked into the C fallback, and its build."""
    import casadi as ca

    st = fallback_settings(system, mpc)
    n = MPCCNames.of(name)
    sizes = _sources(system, st, name)[-1]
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
            "horizon": int(st.horizon),
            "q": list(st.q),
            "r": list(st.r),
            "terminal_lqr": bool(st.terminal_lqr),
            "state_constraints": bool(st.state_constraints),
            "constraint_margin": float(st.constraint_margin),
            "max_iter": int(st.max_iter),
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
