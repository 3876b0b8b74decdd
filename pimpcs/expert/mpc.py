"""Nonlinear MPC expert for any system (CasADi, multiple shooting, warm-started).

The decision variables are the states and the applied input ``v_k`` per stage, held over each
period (zero-order hold) and bounded by the input limits (variable bounds); the stage cost
weighs the states and the correction ``u_c,k = v_k - u_e - K x_k`` (the surrogate's output), and
the first correction is returned. The predicted states keep the system's state constraints,
tightened by a margin. The prediction model is one RK4 step per period of the system's ``f``
(the same definition the simulator integrates). The terminal cost is the LQR cost-to-go of the
stabilised linearisation, so a short horizon still reaches the goal.

Variables are ordered ``x0, v0, x1, v1, ..., xN`` and the constraints are the dynamics, stage by
stage, with the initial state fixed by variable bounds: the layout fatrop's structure detection
needs. With every bound a variable bound, ``g`` holds only the dynamics.

The solver runs interpreted in CasADi's virtual machine or, with ``backend`` ``generated`` (and
``auto`` where a C compiler is present), as CasADi-generated C (:mod:`pimpcs.expert.codegen`):
the same algorithm on the same NLP, with qrqp's factorization reused while its active set is
unchanged (:mod:`pimpcs.expert.codegen`), faster per warm solve (benchmarks/bench_expert.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg

from pimpcs.expert import codegen
from pimpcs.expert.estimation import Estimator, rk4_disturbed
from pimpcs.systems.augmented import DisturbanceAugmented, plant
from pimpcs.systems.base import System, check_length, rk4
from pimpcs.util import interrupts
from pimpcs.util.schema import setting, validate

SOLVERS = ("sqpmethod", "fatrop", "ipopt")
BACKENDS = ("auto", "generated", "interpreted")


@dataclass(frozen=True)
class MPCSettings:
    """Horizon, weights, constraints and the NLP solver of the expert."""

    horizon: int = setting(20, ge=1)
    # stage weights on s and u_c; null: the system's defaults (:meth:`for_system` fills them)
    q: tuple[float, ...] | None = setting(None, ge=0)
    r: tuple[float, ...] | None = setting(None, gt=0)
    terminal_lqr: bool = True
    state_constraints: bool = True  # the system's state box on the predicted states
    # Constraint tightening: the plant integrates between the prediction nodes and meets
    # disturbances the model lacks, so a plan that touches a bound exactly crosses it by a few
    # mm in closed loop. Keeping the predictions constraint_margin inside the box keeps the
    # real states in it (a plant at a bound at its goal settles the margin inside it).
    constraint_margin: float = setting(0.05, ge=0, lt=0.5)
    solver: str = setting("sqpmethod", choices=SOLVERS)
    # retried when the main solver fails; null disables
    fallback: str | None = setting("ipopt", choices=SOLVERS)
    max_iter: int = setting(50, ge=1)
    # How the main solver runs: CasADi-generated C (sqpmethod only) or CasADi's interpreter;
    # auto: generated where a C compiler is present. Same solutions, so not part of cache keys.
    backend: str = setting("auto", choices=BACKENDS, cache_key=False)
    # Offset-free MPC (expert=offset_free; pimpcs.expert.estimation): a constant disturbance on
    # the velocity states in the prediction model, estimated by an observer from the measured
    # states, and the cost's steady-state target (x_s, v_s) computed from the estimate.
    disturbance_model: bool = False
    observer_gain: float = setting(0.2, gt=0, le=1)  # low-pass gain of the disturbance observer
    # Delay-aware MPC: periods between measurement and action the MPC predicts across with the
    # inputs it commanded since (0: none)
    delay: int = setting(0, ge=0)

    def __post_init__(self) -> None:
        validate(self, "expert")
        if self.backend == "generated" and self.solver != "sqpmethod":
            raise ValueError(
                f"expert.backend=generated with expert.solver={self.solver}: only sqpmethod is "
                "generated as C; valid: expert.solver=sqpmethod, or expert.backend=auto / "
                "interpreted"
            )
        if self.disturbance_model:
            for key, name in (("solver", self.solver), ("fallback", self.fallback)):
                if name == "fatrop":
                    raise ValueError(
                        f"expert.{key}=fatrop: the offset-free MPC's parameters (the "
                        "disturbance and the target) are not passed to fatrop here; valid with "
                        "expert.disturbance_model=true: sqpmethod, ipopt"
                    )
            if self.backend == "generated":
                raise ValueError(
                    "expert.backend=generated: the offset-free MPC (expert.disturbance_model="
                    "true) runs interpreted; valid: auto, interpreted"
                )

    @property
    def estimates(self) -> bool:
        """Whether the MPC estimates before it solves (a disturbance, or across a delay)."""
        return self.disturbance_model or self.delay > 0

    def for_system(self, system: System) -> MPCSettings:
        """These settings with null weights set to the system's defaults, sizes checked."""
        q = self.q if self.q is not None else system.default_q
        r = self.r if self.r is not None else system.default_r
        check_length("expert.q", q, system.nx, f"one per state of {system.name}")
        check_length("expert.r", r, system.nu, f"one per input of {system.name}")
        return replace(self, q=tuple(q), r=tuple(r))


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


def terminal_weight(system: System, st: MPCSettings) -> np.ndarray:
    """LQR cost-to-go of the linearisation closed by the stabilizer, weights Q, R."""
    Ad, Bd = system.linear_discrete
    Acl = Ad + Bd @ system.K
    Q, R = np.diag(st.q), np.diag(st.r)
    return scipy.linalg.solve_discrete_are(Acl, Bd, Q, R)


def _nlp(system: System, st: MPCSettings) -> tuple[dict, np.ndarray, np.ndarray, int]:
    """The NLP ``{x, f, g}`` of (system, settings), its variable bounds and size (SX).

    With ``st.disturbance_model`` the NLP has parameters ``p = (d, x_s, v_s)``: the prediction
    is ``s' = f(s, v) + E d`` and the costs weigh deviations from the steady-state target
    ``(x_s, v_s)`` (:func:`pimpcs.expert.estimation.target_problem`) instead of from the goal.
    """
    N = st.horizon
    nx, nu = system.nx, system.nu
    xs = ca.SX.sym("s", nx)
    vs = ca.SX.sym("v", nu)
    if st.disturbance_model:
        d = ca.SX.sym("d", len(system.velocity_states))
        x_t, v_t = ca.SX.sym("x_s", nx), ca.SX.sym("v_s", nu)
        fd = ca.Function("step", [xs, vs, d], [rk4_disturbed(system, xs, vs, d, system.dt_c)])

        def step(x, v):
            return fd(x, v, d)

    else:
        d, x_t, v_t = None, None, ca.DM(system.u_e)  # the goal (0) and its input
        step = ca.Function("step", [xs, vs], [rk4(xs, vs, system, system.dt_c)])
    K = ca.DM(system.K)
    Q, R = ca.DM(np.diag(st.q)), ca.DM(np.diag(st.r))
    Pf = ca.DM(terminal_weight(system, st) if st.terminal_lqr else np.diag(st.q))

    X = [ca.SX.sym(f"x{k}", nx) for k in range(N + 1)]
    V = [ca.SX.sym(f"v{k}", nu) for k in range(N)]
    w, g = [], []
    J = 0
    for k in range(N):
        w += [X[k], V[k]]
        dx = X[k] - x_t if d is not None else X[k]
        u_c = V[k] - v_t - K @ dx  # at the goal: the correction v_k - u_e - K x_k
        J += ca.bilin(Q, dx, dx) + ca.bilin(R, u_c, u_c)
        g.append(X[k + 1] - step(X[k], V[k]))
    w.append(X[N])
    dN = X[N] - x_t if d is not None else X[N]
    J += ca.bilin(Pf, dN, dN)
    nlp = {"x": ca.vertcat(*w), "f": J, "g": ca.vertcat(*g)}
    if d is not None:
        nlp["p"] = ca.vertcat(d, x_t, v_t)
    nw = (nx + nu) * N + nx
    lbx = np.full(nw, -np.inf)
    ubx = np.full(nw, np.inf)
    lo, hi = system.state_lower, system.state_upper
    for k in range(N + 1):
        i = k * (nx + nu)
        if st.state_constraints and k > 0:
            lbx[i : i + nx] = np.where(np.isfinite(lo), lo + st.constraint_margin, -np.inf)
            ubx[i : i + nx] = np.where(np.isfinite(hi), hi - st.constraint_margin, np.inf)
        if k < N:
            lbx[i + nx : i + nx + nu] = system.u_lower
            ubx[i + nx : i + nx + nu] = system.u_upper
    return nlp, lbx, ubx, nw


@lru_cache(maxsize=16)
def _compiled(system: System, st: MPCSettings) -> tuple:
    """The NLP of (system, settings) and its solvers: bounds, size, ``{name: nlpsol}``, and
    the C source of the generated main solver (None unless ``st.solver`` is sqpmethod)."""
    nlp, lbx, ubx, nw = _nlp(system, st)
    ng = int(nlp["g"].numel())
    lbg_a = np.zeros(ng)  # the dynamics: g = 0
    solvers = {}
    for name in {st.solver, st.fallback} - {None}:
        plugin, opts = _solver_options(name, st.max_iter)
        if plugin == "fatrop":
            opts["equality"] = [True] * ng
        solvers[name] = ca.nlpsol(f"mpc_{name}", plugin, nlp, opts)
    src = None
    if st.solver == "sqpmethod" and st.backend != "interpreted" and not st.disturbance_model:
        src = generated_source(nlp, st.max_iter)
    for a in (lbg_a, lbx, ubx):
        a.flags.writeable = False  # shared by every NMPC of the process
    return lbg_a, lbg_a, nw, lbx, ubx, solvers, src


def generated_source(nlp: dict, max_iter: int, reuse_factorization: bool = True) -> str:
    """The C source of ``nlp``'s sqpmethod + qrqp solver with its success check
    (:func:`pimpcs.expert.codegen.generate_source`)."""
    plugin, opts = _solver_options("sqpmethod", max_iter)
    solver = ca.nlpsol(codegen.NAME, plugin, nlp, opts)
    check = codegen.check_function(codegen.kkt_function(nlp))
    return codegen.generate_source(solver, check, reuse_factorization)


def solver_library(system: System, settings: MPCSettings, cache_root: str | None) -> str | None:
    """The generated main solver of (system, settings) as a shared library, from the artifact
    cache under ``cache_root`` (built there on a miss; once per process without one); None
    where the settings use the interpreted solver or no solver can be built (logged once).
    Call it where workers are started, and give them the path (``NMPC(library=...)``)."""
    system = plant(system)  # an augmented state's MPC is its base's
    st = settings.for_system(system)
    src = _compiled(system, st)[-1]
    if src is None:
        return None
    lib = codegen.library(src, cache_root)
    if lib is None and st.backend == "generated":
        raise RuntimeError(
            "expert.backend=generated: the generated MPC solver could not be built (no C "
            "compiler or a failed build; see the log); use expert.backend=auto"
        )
    return None if lib is None else str(lib)


def for_workers(system: System, settings: MPCSettings, cache_root: str | None) -> tuple:
    """``(settings, library)`` to hand to the worker processes of a parallel stage: the library
    resolved here once, and the settings made interpreted where none can be built (so that no
    worker retries a failed build)."""
    lib = solver_library(system, settings, cache_root)
    if lib is None and settings.backend != "interpreted":
        settings = replace(settings, backend="interpreted")
    return settings, lib


@dataclass
class NMPC:
    """A stateful MPC policy for one trajectory: call :meth:`reset`, then the instance."""

    params: System
    settings: MPCSettings = field(default_factory=MPCSettings)
    # the generated solver's library (:func:`solver_library`, resolved once by the caller that
    # starts workers); None: built or loaded once per process
    library: str | None = None

    def __post_init__(self) -> None:
        # an augmented system's state (s, d) (a surrogate's input, learner.inputs=disturbance):
        # the offset-free MPC of its base solves from s with d known instead of estimated
        self.augmented: DisturbanceAugmented | None = None
        if isinstance(self.params, DisturbanceAugmented):
            if not self.settings.disturbance_model:
                raise ValueError(
                    "learner.inputs=disturbance needs the offset-free expert: set "
                    "expert=offset_free (expert.disturbance_model=true)"
                )
            self.augmented, self.params = self.params, self.params.base
        self._build()
        self.stats: list[SolveStats] = []
        self.estimator = None  # set below; reset() needs the attribute
        st = self.settings
        if st.estimates:
            self.estimator = Estimator(self.params, st)
        self.reset()

    # ---- construction -------------------------------------------------------------------
    def terminal_weight(self) -> np.ndarray:
        return terminal_weight(self.params, self.settings)

    def _build(self) -> None:
        """The NLP and its solvers, built once per process for each (system, settings): the
        CasADi functions are stateless, so every NMPC of a worker (one per rollout chunk, the
        timing runs, the safety filter's fallback) shares them; only the warm start is its own."""
        st = self.settings.for_system(self.params)
        self.settings = st
        built = _compiled(self.params, st)
        self._lbg, self._ubg, self._nw, self._lbx, self._ubx, self._solvers, src = built
        self._generated = None
        if src is not None:
            lib = self.library or codegen.library(src, None)
            if lib is None and st.backend == "generated":
                raise RuntimeError(
                    "expert.backend=generated: the generated MPC solver could not be built "
                    "(no C compiler or a failed build; see the log); use expert.backend=auto"
                )
            if lib is not None:
                bounds = (self._lbx, self._ubx, self._lbg, self._ubg)
                nx = self.params.nx
                self._generated = codegen.GeneratedSolver(lib, bounds, nx, st.max_iter)

    @property
    def backend(self) -> str:
        """The main solver's backend in use: ``generated`` or ``interpreted``."""
        return "interpreted" if self._generated is None else "generated"

    # ---- online -------------------------------------------------------------------------
    def reset(self) -> None:
        """Start a new trajectory: no warm start, no disturbance estimate or input history."""
        self._forget_plan()
        if self.estimator is not None:
            self.estimator.reset()

    def _forget_plan(self) -> None:
        self._w0: np.ndarray | None = None
        self._lam_g0: np.ndarray | None = None
        self._lam_x0: np.ndarray | None = None

    def warm_state(self) -> tuple:
        """The warm start the next solve uses (last plan and multipliers), to save and restore
        when one MPC serves several episodes (the safety filter's fallback)."""
        return self._w0, self._lam_g0, self._lam_x0

    def set_warm_state(self, state: tuple) -> None:
        self._w0, self._lam_g0, self._lam_x0 = state

    def planned_correction(self, w: np.ndarray, k: int) -> np.ndarray:
        """Stage ``k``'s correction ``v_k - u_e - K x_k`` in a plan ``w`` (a warm state's
        first entry)."""
        nx, n = self.params.nx, self.params.nx + self.params.nu
        x, v = w[k * n : k * n + nx], w[k * n + nx : (k + 1) * n]
        return np.asarray(v - self.params.u_e - self.params.K @ x, dtype=float)

    def _guess(self, s0: np.ndarray) -> np.ndarray:
        """Shift the previous plan one stage (warm start), or hold ``s0`` with ``u_c = 0``."""
        nx = self.params.nx
        n = nx + self.params.nu
        if self._w0 is None:
            system = self.params
            v = np.clip(system.u_e + system.K @ s0, system.u_lower, system.u_upper)
            w = np.zeros(self._nw)
            for k in range(self.settings.horizon + 1):
                w[k * n : k * n + nx] = s0
                if k < self.settings.horizon:
                    w[k * n + nx : (k + 1) * n] = v
            return w
        w = np.concatenate([self._w0[n:], self._w0[-n:]])
        w[-nx:] = self._w0[-nx:]
        w[:nx] = s0
        return w

    def _solve_with(self, name: str, s0: np.ndarray, w0: np.ndarray) -> tuple[Any, SolveStats]:
        if self._generated is not None and name == self.settings.solver:
            t0 = time.perf_counter()
            r = self._generated.solve(s0, w0, self._lam_x0, self._lam_g0)
            wall = time.perf_counter() - t0
            interrupts.check_swallowed()
            stats = SolveStats(name, r.success, r.status, r.iterations, wall)
            return {"x": r.x, "lam_g": r.lam_g, "lam_x": r.lam_x}, stats
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[: self.params.nx] = ubx[: self.params.nx] = s0
        p = self.estimator.parameters() if self.settings.disturbance_model else None
        args: dict[str, Any] = dict(x0=w0, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        if p is not None:
            args["p"] = p
        if self._lam_g0 is not None:
            args["lam_g0"], args["lam_x0"] = self._lam_g0, self._lam_x0
        solver = self._solvers[name]
        t0 = time.perf_counter()
        sol = solver(**args)
        wall = time.perf_counter() - t0
        interrupts.check_swallowed()  # a Ctrl-C the solver turned into a failed status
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
        nx, nu = self.params.nx, self.params.nu
        s0 = np.asarray(s0, dtype=float).ravel()
        if self.augmented is not None:  # (s, d): the disturbance known, its target solved
            self.estimator.set_disturbance(s0[nx:])
        s0 = s0[:nx].reshape(nx) if self.augmented is not None else s0.reshape(nx)
        st = self.settings
        sol, stats = self._solve_with(st.solver, s0, self._guess(s0))
        if not stats.success and st.fallback is not None:
            self._forget_plan()
            sol2, stats2 = self._solve_with(st.fallback, s0, self._guess(s0))
            stats2.wall_s += stats.wall_s
            stats2.fallback_used = True
            sol, stats = sol2, stats2
        w = np.array(sol["x"], dtype=float).ravel()  # a copy: the generated solver's buffers
        if np.all(np.isfinite(w)):
            self._w0 = w
            self._lam_g0 = np.array(sol["lam_g"], dtype=float).ravel()
            self._lam_x0 = np.array(sol["lam_x"], dtype=float).ravel()
        else:
            self._forget_plan()
            w = self._guess(s0)
        self.stats.append(stats)
        system = self.params
        # the first correction u_c = v_0 - u_e - K s_0
        u_c = w[nx : nx + nu] - system.u_e - system.K @ s0
        return u_c, stats

    def __call__(self, s: np.ndarray) -> np.ndarray:
        """Policy interface of :func:`pimpcs.simulation.simulate.simulate` (batch of one state)."""
        s = np.atleast_2d(s)
        if s.shape[0] != 1:
            raise ValueError("NMPC is a single-trajectory policy; simulate one state at a time")
        if self.estimator is None or self.augmented is not None:
            u_c, _ = self.solve(s[0])
            return u_c[None, :]
        # offset-free / delay-aware: solve from the estimated state, with the estimate
        y = np.asarray(s[0], dtype=float)
        s_hat = self.estimator.state(y)
        u_c, _ = self.solve(s_hat)
        system = self.params
        v = np.clip(u_c + system.u_e + system.K @ s_hat, system.u_lower, system.u_upper)
        self.estimator.record(v)
        # the correction that makes the control law applied to y command v
        return (v - system.u_e - system.K @ y)[None, :]
