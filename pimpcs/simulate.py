"""Closed-loop simulator: zero-order hold at ``dt_c``, RK4 substeps of the true ODE.

A *policy* maps a batch of states ``(B, 6)`` to corrections ``u_c`` ``(B, 2)``. Batch policies
(the surrogate) simulate all initial states at once; stateful single-trajectory policies (the
MPC) are called with ``B = 1``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from pimpcs.dynamics import NU, NX, QuadrotorParams, SimSettings, rk4, total_thrust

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
    u = ca.fmin(ca.fmax(total_thrust(s, uc, p), p.u_min), p.u_max)
    x, h = s, p.dt_c / substeps
    for _ in range(substeps):
        x = rk4(x, u, p, h)
    return ca.Function("plant", [s, uc], [x, u])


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


def simulate(policy: Policy, s0: np.ndarray, p: QuadrotorParams, sim: SimSettings) -> Rollout:
    """Run ``policy`` in closed loop from each row of ``s0`` for ``sim.steps`` periods."""
    s0 = np.atleast_2d(np.asarray(s0, dtype=float))
    if s0.shape[1] != NX:
        raise ValueError(f"initial states must have shape (B, {NX}), got {s0.shape}")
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


def zero_policy(s: np.ndarray) -> np.ndarray:
    """``u_c = 0``: the stabilizer alone (hover hold)."""
    return np.zeros((s.shape[0], NU))
