"""What an offset-free, delay-aware MPC estimates before it solves.

- **The disturbance model**: a constant disturbance ``d`` (an acceleration) on the system's
  velocity states (:attr:`~pimpcs.systems.base.System.velocity_states`), ``s' = f(s, u) + E d``.
  A mass error, a steady external force and a weak actuator all show up there as a constant
  acceleration the nominal model lacks; with ``d`` estimated and the MPC's steady-state target
  computed from it (:mod:`pimpcs.expert.mpc`), a constant mismatch leaves no offset.
- **The observer**: the states are measured, so each new measurement ``y_k`` is compared with
  the model's one-step prediction from the previous one and the input applied then,
  ``e = y_k - F(y_{k-1}, v, d_hat)``; ``d_hat <- d_hat + gain * G^+ e`` with ``G = dF/dd`` (the
  least-squares disturbance that explains the innovation, low-pass filtered by ``gain``). A
  constant ``d`` is a fixed point: ``e = 0`` once ``d_hat = d``.
- **The delay predictor**: with ``delay`` periods between measurement and action, the
  measurement ``y_k = s_{k-delay}``; the MPC solves from the state predicted forward with the
  inputs it commanded since, ``s_hat = F(...F(y_k, v_{k-delay}), ..., v_{k-1})`` (a Smith-type
  predictor), so its plan starts where the plant will be when the input acts.

Both are written here once: the NMPC (:class:`~pimpcs.expert.mpc.NMPC`) calls
:class:`Estimator` per step, and the surrogates that carry the expert's estimate will call the
same class at run time.
"""

from __future__ import annotations

from collections import deque
from functools import lru_cache

import casadi as ca
import numpy as np

from pimpcs.systems.augmented import DisturbanceAugmented, disturbance_matrix
from pimpcs.systems.base import System, saturate, total_input

__all__ = [
    "Estimator",
    "ObservedPolicy",
    "disturbance_matrix",
    "model_step",
    "rk4_disturbed",
    "target_problem",
]


def rk4_disturbed(system: System, s, v, d, h: float):
    """One RK4 step of ``f(s, v) + E d`` with ``v`` and ``d`` held (CasADi symbols): the
    stages of :func:`pimpcs.systems.base.rk4`, whose ``f`` takes a force per disturbance axis
    rather than an acceleration per velocity state."""
    E = ca.DM(disturbance_matrix(system))

    def fun(x):
        return system.f(x, v) + E @ d

    k1 = fun(s)
    k2 = fun(s + 0.5 * h * k1)
    k3 = fun(s + 0.5 * h * k2)
    k4 = fun(s + h * k3)
    return s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


@lru_cache(maxsize=16)
def model_step(system: System) -> ca.Function:
    """``(s, v, d) -> (F(s, v, d), dF/dd)``: one control period of the prediction model."""
    nd = len(system.velocity_states)
    s, v, d = ca.SX.sym("s", system.nx), ca.SX.sym("v", system.nu), ca.SX.sym("d", nd)
    x = rk4_disturbed(system, s, v, d, system.dt_c)
    return ca.Function("model_step", [s, v, d], [x, ca.jacobian(x, d)])


@lru_cache(maxsize=16)
def target_problem(system: System, settings) -> tuple:
    """The steady-state target of the offset-free MPC: ``(x_s, v_s)`` nearest the goal with
    ``f(x_s, v_s) + E d = 0`` inside the (tightened) state box and the input box, as an NLP in
    the parameter ``d``: ``min x_s' Q x_s + 1e-3 (v_s - u_e)' R (v_s - u_e)`` (the small input
    term makes it unique where the states leave the input free). Returns the solver and its
    bounds ``(solver, lbx, ubx, lbg)``."""
    settings = settings.for_system(system)  # null weights: the system's defaults
    nx, nu = system.nx, system.nu
    E = ca.DM(disturbance_matrix(system))
    x, v = ca.SX.sym("x_s", nx), ca.SX.sym("v_s", nu)
    d = ca.SX.sym("d", E.shape[1])
    du = v - ca.DM(system.u_e)
    cost = ca.bilin(ca.DM(np.diag(settings.q)), x, x) + 1e-3 * ca.bilin(
        ca.DM(np.diag(settings.r)), du, du
    )
    nlp = {"x": ca.vertcat(x, v), "p": d, "f": cost, "g": system.f(x, v) + E @ d}
    opts = {
        "print_time": False,
        "error_on_fail": False,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "qpsol": "qrqp",
        "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
        "max_iter": 50,
    }
    solver = ca.nlpsol("mpc_target", "sqpmethod", nlp, opts)
    lo, hi, m = system.state_lower, system.state_upper, settings.constraint_margin
    lbx = np.concatenate([np.where(np.isfinite(lo), lo + m, -np.inf), system.u_lower])
    ubx = np.concatenate([np.where(np.isfinite(hi), hi - m, np.inf), system.u_upper])
    if not settings.state_constraints:
        lbx[:nx], ubx[:nx] = -np.inf, np.inf
    return solver, lbx, ubx, np.zeros(nx)


class Estimator:
    """Per trajectory: the disturbance estimate, its steady-state target and the
    delay-compensated state, for the MPC settings ``settings`` (``disturbance_model``,
    ``observer_gain``, ``delay``).

    Call :meth:`state` with each measurement (it returns the state to solve from), then
    :meth:`record` with the input commanded from it; :meth:`parameters` are the NLP's
    ``(d, x_s, v_s)``. Without the disturbance model ``d_hat`` stays 0 (a delay predictor
    alone); with ``delay=0`` the MPC solves from the measurement.
    """

    def __init__(self, system: System, settings, targets: bool = True) -> None:
        settings = settings.for_system(system)
        self.system = system
        self.disturbance = bool(settings.disturbance_model)
        # the steady-state target per estimate: the MPC's cost needs it, a surrogate that maps
        # (s, d_hat) to its input does not (targets=False: d_hat and the predictor only)
        self.targets = bool(targets) and self.disturbance
        self.gain = float(settings.observer_gain)
        self.delay = int(settings.delay)
        self.settings = settings
        self._step = model_step(system)
        self._target = target_problem(system, settings) if self.targets else None
        self.target_failures = 0  # target solves that failed (the previous target kept)
        self.reset()

    def reset(self) -> None:
        self.d_hat = np.zeros(len(self.system.velocity_states))
        self._k = 0  # periods since the start
        self._y_prev: np.ndarray | None = None
        self._inputs: deque[np.ndarray] = deque(maxlen=self.delay + 1)
        self.x_s = np.zeros(self.system.nx)
        self.v_s = np.array(self.system.u_e, dtype=float)
        self._z: np.ndarray | None = None  # the last target solve (warm start)
        if self.targets:
            self._solve_target()

    def _f(self, s: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, G = self._step(s, v, self.d_hat)
        return np.asarray(x, dtype=float).ravel(), np.asarray(G, dtype=float)

    def _solve_target(self) -> None:
        solver, lbx, ubx, lbg = self._target
        z0 = self._z if self._z is not None else np.concatenate([self.x_s, self.v_s])
        sol = solver(x0=np.clip(z0, lbx, ubx), p=self.d_hat, lbx=lbx, ubx=ubx, lbg=lbg, ubg=lbg)
        z = np.asarray(sol["x"], dtype=float).ravel()
        st = solver.stats()
        # a warm start that is already the optimum (d_hat unchanged) ends in a too-small step
        ok = st.get("success", False) or (
            st.get("return_status") == "Search_Direction_Becomes_Too_Small"
            and float(np.max(np.abs(np.asarray(sol["g"], dtype=float)))) < 1e-8
            and np.all((z >= lbx - 1e-9) & (z <= ubx + 1e-9))
        )
        if ok and np.all(np.isfinite(z)):
            self._z = z
            nx = self.system.nx
            self.x_s, self.v_s = z[:nx], z[nx:]
        else:  # no steady state offsets this disturbance (beyond the input box): keep the last
            self.target_failures += 1

    def set_disturbance(self, d: np.ndarray) -> None:
        """A known disturbance instead of the observer's estimate (the expert labelling a
        surrogate's augmented state ``(s, d)``): ``d_hat = d`` and its target."""
        d = np.asarray(d, dtype=float).ravel()
        if d.shape != self.d_hat.shape:
            raise ValueError(f"disturbance of shape {d.shape}, expected {self.d_hat.shape}")
        if self._z is None or not np.array_equal(d, self.d_hat):
            self.d_hat = d.copy()
            self._solve_target()

    def parameters(self) -> np.ndarray:
        """The offset-free NLP's parameters ``(d_hat, x_s, v_s)``."""
        return np.concatenate([self.d_hat, self.x_s, self.v_s])

    def state(self, y: np.ndarray) -> np.ndarray:
        """Update the estimate with the measurement ``y`` and return the state to solve from."""
        y = np.asarray(y, dtype=float).ravel()
        k, dl = self._k, self.delay
        # y = s_{max(k - delay, 0)}; the previous one s_{k-1-delay}, moved by v_{k-1-delay}
        if self.disturbance and self._y_prev is not None and k - dl >= 1:
            v = self._inputs[0]  # the deque is full (k >= delay + 1): v_{k-1-delay}
            pred, G = self._f(self._y_prev, v)
            step, *_ = np.linalg.lstsq(G, y - pred, rcond=None)
            if np.all(np.isfinite(step)):
                self.d_hat = self.d_hat + self.gain * step
                if self.targets:
                    self._solve_target()
        self._y_prev = y
        s = y
        if dl:
            # the inputs applied since the measured state: v_{max(k-delay,0)} .. v_{k-1}
            n_since = min(k, dl)
            for v in list(self._inputs)[len(self._inputs) - n_since :]:
                s, _ = self._f(s, v)
        return s

    def record(self, v: np.ndarray) -> None:
        """The input commanded at this period (after :meth:`state`)."""
        self._inputs.append(np.asarray(v, dtype=float).ravel().copy())
        self._k += 1


class ObservedPolicy:
    """A batch policy of the augmented state ``z = (s, d)`` (:mod:`pimpcs.systems.augmented`)
    run on the plant: per episode an :class:`Estimator` turns each measurement into the state
    to act from (delay-compensated with ``settings.delay``) and the disturbance estimate, the
    policy maps ``(s_hat, d_hat)`` to a correction, and the input that correction commands is
    recorded for the next estimate, exactly as the offset-free expert does at run time.

    :meth:`reset` starts new episodes (the benchmark calls it before each simulation);
    ``estimates`` holds the ``(B, nd)`` estimate of every call since (what a DAgger round
    labels beside the visited states).
    """

    def __init__(self, policy, system: DisturbanceAugmented, settings) -> None:
        self.policy = policy
        self.system = system
        self.plant = system.base
        self.settings = settings
        self.reset()

    def reset(self) -> None:
        self._estimators: list[Estimator] = []
        self.active: np.ndarray | None = None
        self.estimates: list[np.ndarray] = []
        if hasattr(self.policy, "reset"):
            self.policy.reset()

    def set_active(self, active: np.ndarray) -> None:
        self.active = np.asarray(active, dtype=bool)
        if hasattr(self.policy, "set_active"):
            self.policy.set_active(active)

    def __call__(self, y: np.ndarray) -> np.ndarray:
        y = np.atleast_2d(np.asarray(y, dtype=float))
        B, plant = len(y), self.plant
        if len(self._estimators) != B:  # the first call of new episodes
            self._estimators = [Estimator(plant, self.settings, targets=False) for _ in range(B)]
        rows = np.flatnonzero(self.active) if self.active is not None else np.arange(B)
        z = np.zeros((B, self.system.nx))
        z[:, : plant.nx] = y
        for i in rows:
            est = self._estimators[i]
            z[i, : plant.nx] = est.state(y[i])
            z[i, plant.nx :] = est.d_hat
        self.estimates.append(z[:, plant.nx :].copy())
        u_c = np.asarray(self.policy(z), dtype=float).reshape(B, plant.nu)
        s_hat = z[:, : plant.nx]
        v = saturate(total_input(s_hat, u_c, plant), plant)
        for i in rows:
            self._estimators[i].record(v[i])
        # the correction that makes the control law applied to y command v
        return v - plant.u_e - y @ plant.K.T
