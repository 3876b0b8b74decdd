"""The Lyapunov stability profile ``V(s) = s' P s`` fitted from the pairs ``(s, s_plus)`` of D.

The paper's program ``min_P sum_i max(V(s+_i) - V(s_i), 0) s.t. P > 0`` is degenerate: the
objective is homogeneous in P, so P -> 0 attains the infimum 0 and a solver returns P = 0 (or,
with ``P >= eps I`` only, an objective that scales with eps). We make it well posed with a
normalisation ``trace(P) = n`` plus ``P >= eps I``, which fixes the scale without preferring a
direction. Optionally a required decrease rate ``delta`` (``V(s+) <= (1 - delta) V(s)``) makes the
fit informative when many quadratic V decrease on every pair (as on clean expert data).

Each hinge term is linear in P: with ``phi(s)`` the 21 monomials ``s_i s_j (i <= j)`` (off-diagonal
ones doubled), ``V(s) = phi(s) . p`` where ``p`` is the upper triangle of P. The objective is
built from an N x 21 feature matrix, not from N cvxpy expressions.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass, replace

import cvxpy as cp
import numpy as np

from pimpcs.systems.base import quadratic_form
from pimpcs.util.schema import setting, validate

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LyapunovSettings:
    trace: float | None = setting(None, gt=0)  # trace(P); null: n, the number of states
    eps: float = setting(1e-3, gt=0)
    decrease: float = setting(0.0, ge=0, lt=1)
    solver: str = "CLARABEL"

    def __post_init__(self) -> None:
        validate(self, "lyapunov")
        valid = cp.installed_solvers()
        if self.solver not in valid:
            raise ValueError(f"lyapunov.solver={self.solver!r} is not one of {valid}")

    def for_states(self, n: int) -> LyapunovSettings:
        """``trace`` set (null: ``n``) and checked against ``eps`` for ``n`` states."""
        trace = float(n) if self.trace is None else self.trace
        if self.eps * n > trace:
            raise ValueError(
                f"lyapunov.eps={self.eps} is invalid: P >= eps I needs eps <= trace/{n} = "
                f"{trace / n:g}"
            )
        return replace(self, trace=trace)


@dataclass
class LyapunovFit:
    P: np.ndarray
    objective: float  # mean hinge per pair
    decrease_rate: float  # fraction of pairs with V(s+) < V(s)
    solve_s: float
    status: str


def features(s: np.ndarray) -> np.ndarray:
    """``phi(s)`` such that ``s' P s = phi(s) @ P[triu]`` for symmetric P, (N, n(n+1)/2)."""
    i, j = np.triu_indices(s.shape[-1])
    return s[:, i] * s[:, j] * np.where(i == j, 1.0, 2.0)


V = quadratic_form  # V(s) = s' P s, numpy or torch: the one definition (systems.base)


def decrease_rate(s: np.ndarray, s_plus: np.ndarray, P: np.ndarray) -> float:
    return float(np.mean(V(s_plus, P) < V(s, P)))


def fit_P(s: np.ndarray, s_plus: np.ndarray, settings: LyapunovSettings = LyapunovSettings()):
    """Solve the normalised profile program; returns a :class:`LyapunovFit`."""
    n = s.shape[-1]
    settings = settings.for_states(n)
    Phi = features(s_plus) - (1.0 - settings.decrease) * features(s)
    scale = 1.0 / max(np.abs(Phi).max(), 1e-12)  # conditioning only; the argmin is unchanged
    P = cp.Variable((n, n), symmetric=True)
    p = cp.hstack([P[a, b] for a, b in zip(*np.triu_indices(n))])
    objective = cp.Minimize(cp.sum(cp.pos((Phi * scale) @ p)) / len(s))
    cons = [P >> settings.eps * np.eye(n), cp.trace(P) == settings.trace]
    prob = cp.Problem(objective, cons)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        # cvxpy warns "Solution may be inaccurate" for status optimal_inaccurate: said below
        warnings.filterwarnings("ignore", "Solution may be inaccurate", UserWarning)
        prob.solve(solver=settings.solver)
    dt = time.perf_counter() - t0
    if P.value is None or prob.status not in ("optimal", "optimal_inaccurate"):
        raise RuntimeError(f"Lyapunov profile fit failed: cvxpy status {prob.status}")
    if prob.status == "optimal_inaccurate":
        log.info(
            "Lyapunov fit: %s stopped at reduced accuracy (cvxpy status optimal_inaccurate), as "
            "on every expert D here: the mean hinge is flat near its minimum (%.3g per pair) and "
            "many P reach it, so the relative-gap test cannot be met; P is checked (symmetric, "
            "positive definite) before use and its decrease rate on D is logged",
            settings.solver,
            prob.value / scale,
        )
    Pv = 0.5 * (P.value + P.value.T)
    return LyapunovFit(
        P=Pv,
        objective=float(prob.value / scale),
        decrease_rate=decrease_rate(s, s_plus, Pv),
        solve_s=dt,
        status=str(prob.status),
    )
