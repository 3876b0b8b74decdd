"""Closed-loop simulator: zero-order hold at ``dt_c``, RK4 substeps of the true ODE.

A *policy* maps a batch of states ``(B, 6)`` to corrections ``u_c`` ``(B, 2)``. Batch policies
(the surrogate) simulate all initial states at once; stateful single-trajectory policies (the
MPC) are called with ``B = 1``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from types import SimpleNamespace

import casadi as ca
import numpy as np

from pimpcs.dynamics import NU, NX, QuadrotorParams, SimSettings, rk4, saturate, total_thrust
from pimpcs.scenarios import Realization

Policy = Callable[[np.ndarray], np.ndarray]


@dataclass
class Rollout:
    """``states`` (B, T+1, 6), ``u_c`` (B, T, 2) and applied thrusts ``u`` (B, T, 2)."""

    states: np.ndarray
    u_c: np.ndarray
    u: np.ndarray
    dt: float

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.states.shape[1]) * self.dt


@lru_cache(maxsize=32)
def _plant(p: QuadrotorParams, substeps: int) -> ca.Function:
    """One control period of the plant, compiled from :func:`pimpcs.dynamics.f` by CasADi.

    Same expression as the numpy path, evaluated as one call instead of ~40 small numpy ops
    per step (the per-step overhead dominated single-trajectory expert rollouts).
    """
    s, uc = ca.SX.sym("s", NX), ca.SX.sym("uc", NU)
    u = saturate(total_thrust(s, uc, p), p)
    x, h = s, p.dt_c / substeps
    for _ in range(substeps):
        x = rk4(x, u, p, h)
    return ca.Function("plant", [s, uc], [x, u])


@lru_cache(maxsize=32)
def _perturbed_plant(p: QuadrotorParams, substeps: int) -> ca.Function:
    """One period of a perturbed plant: applied thrust ``u`` and ``theta = [m, J, L scales,
    F_x, F_y]`` as inputs, so one compiled function serves every episode of every scenario."""
    s, u, th = ca.SX.sym("s", NX), ca.SX.sym("u", NU), ca.SX.sym("theta", 5)
    q = SimpleNamespace(m=p.m * th[0], J=p.J * th[1], L=p.L * th[2], g=p.g)
    x, h = s, p.dt_c / substeps
    for _ in range(substeps):
        x = rk4(x, u, q, h, th[3:5])  # type: ignore[arg-type]
    return ca.Function("plant_perturbed", [s, u, th], [x])


def plant_step(s: np.ndarray, u_c: np.ndarray, p: QuadrotorParams, substeps: int) -> tuple:
    """Apply ``u = clip(u_e + K s + u_c)`` for one control period; return ``(s_next, u)``.

    ``s`` (B, 6), ``u_c`` (B, 2); the RK4 substeps integrate the true ODE with ``u`` held.
    """
    F = _plant(p, substeps)
    if s.shape[0] > 1:
        F = F.map(s.shape[0])
    x, u = F(s.T, u_c.T)
    return np.asarray(x).T.reshape(s.shape), np.asarray(u).T.reshape(u_c.shape)


def plant_step_numpy(s: np.ndarray, u_c: np.ndarray, p: QuadrotorParams, substeps: int):
    """Reference numpy implementation of :func:`plant_step` (used to test it)."""
    u = np.clip(total_thrust(s, u_c, p), p.u_min, p.u_max)
    h = p.dt_c / substeps
    for _ in range(substeps):
        s = rk4(s, u, p, h)
    return s, u


def simulate(
    policy: Policy,
    s0: np.ndarray,
    p: QuadrotorParams,
    sim: SimSettings,
    real: Realization | None = None,
) -> Rollout:
    """Run ``policy`` in closed loop from each row of ``s0`` for ``sim.steps`` periods.

    With a :class:`~pimpcs.scenarios.Realization` the plant is perturbed per episode (see
    :func:`simulate_perturbed`); without, it is the nominal plant.
    """
    s0 = np.atleast_2d(np.asarray(s0, dtype=float))
    if s0.shape[1] != NX:
        raise ValueError(f"initial states must have shape (B, {NX}), got {s0.shape}")
    if real is not None:
        return simulate_perturbed(policy, s0, p, sim, real)
    B, T = s0.shape[0], sim.steps
    states = np.empty((B, T + 1, NX))
    u_c = np.empty((B, T, NU))
    u = np.empty((B, T, NU))
    states[:, 0] = s0
    s = s0
    for k in range(T):
        uc = np.asarray(policy(s), dtype=float).reshape(B, NU)
        s, uk = plant_step(s, uc, p, sim.substeps)
        u_c[:, k], u[:, k], states[:, k + 1] = uc, uk, s
    return Rollout(states=states, u_c=u_c, u=u, dt=p.dt_c)


def simulate_perturbed(
    policy: Policy, s0: np.ndarray, p: QuadrotorParams, sim: SimSettings, real: Realization
) -> Rollout:
    """Closed loop with the perturbations of ``real``, which the controller never sees.

    Per period ``k``: the controller measures ``y_k = s_{k-d} + noise_k`` (delay ``d``), the
    whole control law acts on it, ``u_cmd = sat(u_e + K y_k + u_c(y_k))``; the actuators pass
    it through a first-order lag and the rotor efficiencies; the plant with its own mass,
    inertia and arm length integrates that thrust under the wind force. ``Rollout.u`` is the
    thrust the rotors produced.
    """
    B, T = s0.shape[0], sim.steps
    if len(real) != B or real.steps < T:
        raise ValueError(f"realization covers {len(real)} x {real.steps}, need {B} x {T}")
    F = _perturbed_plant(p, sim.substeps)
    F = F.map(B) if B > 1 else F
    states = np.empty((B, T + 1, NX))
    u_c = np.empty((B, T, NU))
    u = np.empty((B, T, NU))
    states[:, 0] = s0
    rows = np.arange(B)
    lag = real.lag[:, None]
    u_act = np.tile(p.u_e, (B, 1))  # rotors spin at hover thrust when the episode starts
    crashed = np.zeros(B, dtype=bool)  # below the ground: frozen
    lost = np.zeros(B, dtype=bool)  # flipped past 90 degrees: rotors cut, it falls
    for k in range(T):
        y = states[rows, np.maximum(k - real.delay, 0)] + real.noise[:, k]
        done = crashed | lost
        uc = np.zeros((B, NU))
        if not done.all():
            if hasattr(policy, "set_active"):  # e.g. the safety filter: skip finished rows
                policy.set_active(~done)
            uc = np.asarray(policy(y), dtype=float).reshape(B, NU)
            uc[done] = 0.0
        u_cmd = saturate(total_thrust(y, uc, p), p)
        u_act = lag * u_act + (1.0 - lag) * u_cmd
        uk = real.eff * u_act
        uk[done] = 0.0
        theta = np.hstack([real.scale, real.wind[:, k]])
        x = np.asarray(F(states[:, k].T, uk.T, theta.T)).T.reshape(B, NX)
        x[crashed] = states[crashed, k]
        states[:, k + 1] = x
        u_c[:, k], u[:, k] = uc, uk
        crashed |= x[:, 1] < -sim.crash_depth
        lost |= np.abs(x[:, 2]) > np.pi / 2
    return Rollout(states=states, u_c=u_c, u=u, dt=p.dt_c)


def zero_policy(s: np.ndarray) -> np.ndarray:
    """``u_c = 0``: the stabilizer alone (hover hold)."""
    return np.zeros((s.shape[0], NU))
