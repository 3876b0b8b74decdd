"""Nonlinear MPC for the planar quadrotor (CasADi, multiple shooting, warm-started).

The decision variables are the correction ``u_c`` per stage and the states; the applied thrust
``u_e + K s_k + u_c,k`` is held over each period (zero-order hold) and constrained to the rotor
limits. The prediction model is one RK4 step per period of :func:`pimpcs.dynamics.f` (the same
definition the simulator integrates). The terminal cost is the LQR cost-to-go of the stabilised
linearisation, so a short horizon still lands.

Variables are ordered ``x0, u0, x1, u1, ..., xN`` and constraints per stage "dynamics, then path"
with the initial state fixed by variable bounds: the layout fatrop's structure detection needs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg

from pimpcs.dynamics import NU, NX, QuadrotorParams, rk4, total_thrust
from pimpcs.schema import setting, validate

SOLVERS = ("sqpmethod", "fatrop", "ipopt")


@dataclass(frozen=True)
class MPCSettings:
    """Horizon, weights, constraints and the NLP solver of the expert."""

    horizon: int = setting(20, ge=1)
    q: tuple[float, ...] = setting((1.0, 1.0, 10.0, 5.0, 5.0, 0.5), ge=0, length=NX)
    r: tuple[float, ...] = setting((5.0, 5.0), gt=0, length=NU)
    terminal_lqr: bool = True
    y_nonneg: bool = True  # state constraint y >= y_margin on predicted states
    # Constraint tightening: the plant integrates between the prediction nodes and meets
    # disturbances the model lacks, so a plan that touches y = 0 exactly dips a few mm below
    # it in closed loop. Keeping the predicted height y_margin above ground keeps the real one
    # >= 0 (and the drone settles y_margin above the pad, inside the landing region).
    y_margin: float = setting(0.05, ge=0, lt=0.5)
    solver: str = setting("sqpmethod", choices=SOLVERS)
    # retried when the main solver fails; null disables
    fallback: str | None = setting("ipopt", choices=SOLVERS)
    max_iter: int = setting(50, ge=1)

    def __post_init__(self) -> None:
        validate(self, "expert")


@dataclass
class SolveStats:
    """One solve: solver used, success, return status, iterations, wall time (s)."""

    solver: str
    success: bool
    status: str
    iterations: int
    wall_s: float
    fallback_used: bool = False


def _solver_options(name: str, max_iter: int) -> tuple[str, dict[str, Any]]:
    common: dict[str, Any] = {"print_time": False, "error_on_fail": False, "expand": True}
    if name == "sqpmethod":
        return "sqpmethod", common | {
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "max_iter": max_iter,
        }
    if name == "fatrop":
        return "fatrop", common | {
            "structure_detection": "auto",
            "fatrop": {"print_level": 0, "max_iter": max(max_iter, 100)},
        }
    if name == "ipopt":
        return "ipopt", common | {
            "ipopt": {
                "print_level": 0,
                "max_iter": max(max_iter, 200),
                "sb": "yes",
                "warm_start_init_point": "yes",
                # A fallback from a diverged state can take seconds; a normal solve ~5 ms.
                "max_wall_time": 0.25,
            }
        }
    raise ValueError(f"unknown solver {name!r}; valid: {list(SOLVERS)}")


@dataclass
class NMPC:
    """A stateful MPC policy for one trajectory: call :meth:`reset`, then the instance."""

    params: QuadrotorParams
    settings: MPCSettings = field(default_factory=MPCSettings)

    def __post_init__(self) -> None:
        self._build()
        self.stats: list[SolveStats] = []
        self.reset()

    # ---- construction -------------------------------------------------------------------
    def terminal_weight(self) -> np.ndarray:
        """LQR cost-to-go of the linearisation closed by the stabilizer, weights Q, R."""
        p, st = self.params, self.settings
        Ad, Bd = p.linear_discrete
        Acl = Ad + Bd @ p.K
        Q, R = np.diag(st.q), np.diag(st.r)
        return scipy.linalg.solve_discrete_are(Acl, Bd, Q, R)

    def _build(self) -> None:
        p, st = self.params, self.settings
        N = st.horizon
        xs = ca.SX.sym("s", NX)
        us = ca.SX.sym("uc", NU)
        u_tot = total_thrust(xs, us, p)
        step = ca.Function("step", [xs, us], [rk4(xs, u_tot, p, p.dt_c)])
        thrust = ca.Function("thrust", [xs, us], [u_tot])
        Q, R = ca.DM(np.diag(st.q)), ca.DM(np.diag(st.r))
        Pf = ca.DM(self.terminal_weight() if st.terminal_lqr else np.diag(st.q))

        X = [ca.SX.sym(f"x{k}", NX) for k in range(N + 1)]
        U = [ca.SX.sym(f"u{k}", NU) for k in range(N)]
        w, g, lbg, ubg = [], [], [], []
        J = 0
        for k in range(N):
            w += [X[k], U[k]]
            J += ca.bilin(Q, X[k], X[k]) + ca.bilin(R, U[k], U[k])
            g.append(X[k + 1] - step(X[k], U[k]))
            lbg += [0.0] * NX
            ubg += [0.0] * NX
            g.append(thrust(X[k], U[k]))
            lbg += [p.u_min] * NU
            ubg += [p.u_max] * NU
        w.append(X[N])
        J += ca.bilin(Pf, X[N], X[N])
        nlp = {"x": ca.vertcat(*w), "f": J, "g": ca.vertcat(*g)}
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._nw = (NX + NU) * N + NX
        lbx = np.full(self._nw, -np.inf)
        ubx = np.full(self._nw, np.inf)
        if st.y_nonneg:
            for k in range(1, N + 1):
                lbx[k * (NX + NU) + 1] = st.y_margin
        self._lbx, self._ubx = lbx, ubx
        self._solvers = {}
        for name in {st.solver, st.fallback} - {None}:
            plugin, opts = _solver_options(name, st.max_iter)
            if plugin == "fatrop":
                opts["equality"] = [bool(v) for v in self._lbg == self._ubg]
            self._solvers[name] = ca.nlpsol(f"mpc_{name}", plugin, nlp, opts)

    # ---- online -------------------------------------------------------------------------
    def reset(self) -> None:
        self._w0: np.ndarray | None = None
        self._lam_g0: np.ndarray | None = None
        self._lam_x0: np.ndarray | None = None

    def warm_state(self) -> tuple:
        """The warm start the next solve uses (last plan and multipliers), to save and restore
        when one MPC serves several episodes (the safety filter's fallback)."""
        return self._w0, self._lam_g0, self._lam_x0

    def set_warm_state(self, state: tuple) -> None:
        self._w0, self._lam_g0, self._lam_x0 = state

    def _guess(self, s0: np.ndarray) -> np.ndarray:
        """Shift the previous plan one stage (warm start), or hold ``s0`` with ``u_c = 0``."""
        n = NX + NU
        if self._w0 is None:
            w = np.zeros(self._nw)
            for k in range(self.settings.horizon + 1):
                w[k * n : k * n + NX] = s0
            return w
        w = np.concatenate([self._w0[n:], self._w0[-n:]])
        w[-NX:] = self._w0[-NX:]
        w[:NX] = s0
        return w

    def _solve_with(self, name: str, s0: np.ndarray, w0: np.ndarray) -> tuple[Any, SolveStats]:
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[:NX] = ubx[:NX] = s0
        args: dict[str, Any] = dict(x0=w0, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        if self._lam_g0 is not None:
            args["lam_g0"], args["lam_x0"] = self._lam_g0, self._lam_x0
        solver = self._solvers[name]
        t0 = time.perf_counter()
        sol = solver(**args)
        wall = time.perf_counter() - t0
        st = solver.stats()
        stats = SolveStats(
            solver=name,
            success=bool(st.get("success", False)),
            status=str(st.get("return_status", "unknown")),
            iterations=int(st.get("iter_count", -1)),
            wall_s=wall,
        )
        return sol, stats

    def solve(self, s0: np.ndarray) -> tuple[np.ndarray, SolveStats]:
        """Optimal first correction ``u_c`` from state ``s0``, with its solve statistics.

        A failed solve is retried once with the fallback solver from a cold start; if that
        fails too the returned stats say so (``success=False``) and the caller must flag it.
        """
        s0 = np.asarray(s0, dtype=float).reshape(NX)
        st = self.settings
        sol, stats = self._solve_with(st.solver, s0, self._guess(s0))
        if not stats.success and st.fallback is not None:
            self.reset()
            sol2, stats2 = self._solve_with(st.fallback, s0, self._guess(s0))
            stats2.wall_s += stats.wall_s
            stats2.fallback_used = True
            sol, stats = sol2, stats2
        w = np.asarray(sol["x"]).ravel()
        if np.all(np.isfinite(w)):
            self._w0 = w
            self._lam_g0 = np.asarray(sol["lam_g"]).ravel()
            self._lam_x0 = np.asarray(sol["lam_x"]).ravel()
        else:
            self.reset()
            w = self._guess(s0)
        self.stats.append(stats)
        return w[NX : NX + NU].copy(), stats

    def __call__(self, s: np.ndarray) -> np.ndarray:
        """Policy interface of :func:`pimpcs.simulate.simulate` (batch of one state)."""
        s = np.atleast_2d(s)
        if s.shape[0] != 1:
            raise ValueError("NMPC is a single-trajectory policy; simulate one state at a time")
        u_c, _ = self.solve(s[0])
        return u_c[None, :]
