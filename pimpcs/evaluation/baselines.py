"""Baseline controllers every benchmark shows beside the surrogates.

- ``mpc``: the NMPC expert itself (simulated per episode, cached);
- ``lqr``: a textbook full-state discrete LQR of the linearisation at the goal closed by the
  stabilizer, no constraints (the plant still saturates its inputs): what a benchmark must beat
  to show that the MPC, and a surrogate of it, bring anything;
- ``zero``: no correction, the fixed stabilizer alone (if the system has one).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from pimpcs.simulation.simulate import zero_policy
from pimpcs.systems.base import System

BASELINES = ("mpc", "lqr", "zero")


class LQRPolicy:
    """``u_c = -K_lqr (s - s_ref)``: discrete LQR on ``(A_d + B_d K, B_d)`` with weights Q, R.

    It regulates to the centre of the goal box (0 in the components the box leaves free):
    e.g. the middle of a goal box that rests on a constraint, so the unconstrained LQR does
    not aim at the constraint itself.
    """

    def __init__(self, system: System, q: tuple[float, ...], r: tuple[float, ...]) -> None:
        Ad, Bd = system.linear_discrete
        A = Ad + Bd @ system.K
        Q, R = np.diag(q), np.diag(r)
        X = scipy.linalg.solve_discrete_are(A, Bd, Q, R)
        self.K = np.linalg.solve(R + Bd.T @ X @ Bd, Bd.T @ X @ A)
        lo, hi = system.goal_lower, system.goal_upper
        both = np.isfinite(lo) & np.isfinite(hi)
        self.s_ref = np.where(both, 0.5 * (np.where(both, lo, 0) + np.where(both, hi, 0)), 0.0)

    def __call__(self, s: np.ndarray) -> np.ndarray:
        return -(s - self.s_ref) @ self.K.T


def batch_baseline(name: str, system: System, q: tuple[float, ...], r: tuple[float, ...]):
    """The batch policy of a baseline other than the MPC (which is per-episode)."""
    if name == "lqr":
        return LQRPolicy(system, q, r)
    if name == "zero":
        return zero_policy(system.nu)
    raise ValueError(f"baseline {name!r} is not a batch policy; valid: ['lqr', 'zero']")
