"""Baseline controllers every benchmark shows beside the surrogates.

- ``mpc``: the NMPC expert itself (simulated per episode, cached);
- ``lqr``: a textbook full-state discrete LQR of the hover linearisation closed by the
  stabilizer, no constraints (the plant still saturates the rotors): what a benchmark must beat
  to show that the MPC, and a surrogate of it, bring anything;
- ``zero``: no correction, the fixed stabilizer alone (it hovers where it starts).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from pimpcs.dynamics import NX, QuadrotorParams
from pimpcs.simulate import zero_policy

BASELINES = ("mpc", "lqr", "zero")


class LQRPolicy:
    """``u_c = -K_lqr (s - s_ref)``: discrete LQR on ``(A_d + B_d K, B_d)`` with weights Q, R.

    ``target`` is the (x, y) it regulates to; the default (0, 0.25) is the centre of the
    landing pad's height range, so the unconstrained LQR does not aim at the ground itself.
    """

    def __init__(
        self,
        p: QuadrotorParams,
        q: tuple[float, ...],
        r: tuple[float, ...],
        target: tuple[float, float] = (0.0, 0.25),
    ) -> None:
        Ad, Bd = p.linear_discrete
        A = Ad + Bd @ p.K
        Q, R = np.diag(q), np.diag(r)
        X = scipy.linalg.solve_discrete_are(A, Bd, Q, R)
        self.K = np.linalg.solve(R + Bd.T @ X @ Bd, Bd.T @ X @ A)
        self.s_ref = np.zeros(NX)
        self.s_ref[:2] = target

    def __call__(self, s: np.ndarray) -> np.ndarray:
        return -(s - self.s_ref) @ self.K.T


def batch_baseline(name: str, p: QuadrotorParams, q: tuple[float, ...], r: tuple[float, ...]):
    """The batch policy of a baseline other than the MPC (which is per-episode)."""
    if name == "lqr":
        return LQRPolicy(p, q, r)
    if name == "zero":
        return zero_policy
    raise ValueError(f"baseline {name!r} is not a batch policy; valid: ['lqr', 'zero']")
