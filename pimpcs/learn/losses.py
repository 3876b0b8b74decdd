"""The four PI-MPCS loss terms, each defined once (torch, differentiable).

- L1  control:   mean_i ||u_c,i - h(s_i)||^2 over D
- L2  dynamics:  mean_i ||s+_i - s^+_i||^2 over D, with the Euler prediction
                 ``s^+ = s + dt_c f(s, u_e + K s + h(s))`` (paper eq. 4)
- L3  Lyapunov:  mean max(V(s^+) - V(s), 0)^2 over the states of D (L3) or D plus the
                 auxiliary states (L3~)
- L4  feasibility: mean max(-y^+, 0)^2 over D (L4) or D plus auxiliary states (L4~). The
                 paper prints ``max(y^+, 0)``, which would penalise flying; its text says the
                 term discourages negative heights, which is what this is.

Squared errors are summed over components and averaged over samples. Every term is the mean
over the samples of a per-row value (``row_*``); the row values reduce over the last axis only,
so the same definitions serve one network on a batch (B, nx), a stacked ensemble on its
members' batches (M, B, nx), one value per member, and CasADi column vectors (one row, the
compiled training step of :mod:`pimpcs.learn.compiled` generates its C from them).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pimpcs.systems.base import (
    System,
    array_kind,
    constraint_values,
    euler_step,
    quadratic_form,
)

TERMS = ("L1", "L2", "L3", "L3~", "L4", "L4~")


@dataclass(frozen=True)
class LossSet:
    """Which terms are on (names from :data:`TERMS`) and the weights ``w1..w4``."""

    name: str
    terms: tuple[str, ...]
    w1: float = 1.0
    w2: float = 1000.0
    w3: float = 1.0
    w4: float = 100.0

    def __post_init__(self) -> None:
        bad = [t for t in self.terms if t not in TERMS]
        if bad or not self.terms:
            raise ValueError(
                f"loss_set.terms={list(self.terms)!r}: unknown term(s) {bad}; valid: {list(TERMS)}"
            )
        if "L3" in self.terms and "L3~" in self.terms or "L4" in self.terms and "L4~" in self.terms:
            raise ValueError(
                f"loss_set.terms={list(self.terms)}: use L3 or L3~ (L4 or L4~), not both"
            )
        for w in ("w1", "w2", "w3", "w4"):
            v = getattr(self, w)
            if not (v >= 0 and v < float("inf")):
                raise ValueError(f"weights.l{w[1]}={v!r} is invalid: must be finite and >= 0")
        object.__setattr__(self, "terms", tuple(self.terms))

    @property
    def uses_aux(self) -> bool:
        return "L3~" in self.terms or "L4~" in self.terms

    @property
    def needs_P(self) -> bool:
        return "L3" in self.terms or "L3~" in self.terms

    def weight(self, term: str) -> float:
        return getattr(self, "w" + term[1])


def _sumsq(x):  # noqa: ANN001, ANN202
    if array_kind(x) == "casadi":  # a CasADi column is one row
        import casadi as ca

        return ca.sumsqr(x)
    return (x**2).sum(-1)


def _hinge(x):  # noqa: ANN001, ANN202
    if array_kind(x) == "casadi":
        import casadi as ca

        return ca.fmax(x, 0)
    return torch.relu(x)


def row_control(u_hat, u_c):  # noqa: ANN001, ANN201
    """L1 of each row: ``||u_c - u_hat||^2``."""
    return _sumsq(u_c - u_hat)


def row_dynamics(s_hat_plus, s_plus, scale=None):  # noqa: ANN001, ANN201
    """L2 of each row: ``||(s+ - s^+) / scale||^2`` (``scale`` None: physical units)."""
    r = s_plus - s_hat_plus
    if scale is not None:
        r = r / scale
    return _sumsq(r)


def row_lyapunov(s, s_hat_plus, P):  # noqa: ANN001, ANN201
    """L3 of each row: ``max(V(s^+) - V(s), 0)^2``."""
    return _hinge(quadratic_form(s_hat_plus, P) - quadratic_form(s, P)) ** 2


def row_feasibility(s_hat_plus, sys: System):  # noqa: ANN001, ANN201
    """L4 of each row: the squared hinge of the state constraints ``g(s^+) <= 0``, summed."""
    return _sumsq(_hinge(constraint_values(s_hat_plus, sys)))


def control_loss(u_hat: torch.Tensor, u_c: torch.Tensor) -> torch.Tensor:
    return row_control(u_hat, u_c).mean(-1)


def dynamics_loss(
    s_hat_plus: torch.Tensor, s_plus: torch.Tensor, scale: torch.Tensor | None = None
) -> torch.Tensor:
    return row_dynamics(s_hat_plus, s_plus, scale).mean(-1)


def lyapunov_loss(s: torch.Tensor, s_hat_plus: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    return row_lyapunov(s, s_hat_plus, P).mean(-1)


def feasibility_loss(s_hat_plus: torch.Tensor, sys: System) -> torch.Tensor:
    """Squared hinge of the system's state constraints ``g(s^+) <= 0``, summed over them."""
    return row_feasibility(s_hat_plus, sys).mean(-1)


def loss_terms(
    model: torch.nn.Module,
    p: System,
    ls: LossSet,
    s: torch.Tensor,
    u_c: torch.Tensor,
    s_plus: torch.Tensor,
    s_aux: torch.Tensor | None = None,
    P: torch.Tensor | None = None,
    l2_scale: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Values of the terms in ``ls`` on one batch of D (and of auxiliary states).

    ``l2_scale`` (nx,) divides the L2 residual per state component (None: physical units).

    One forward pass and one Euler step over the stacked batch ``[D; aux]``: the terms on D use
    the first ``len(s)`` rows, the augmented terms (L3~, L4~) all of them.
    """
    return term_values(model, p, set(ls.terms), s, u_c, s_plus, s_aux, P, l2_scale)


def term_values(
    model: torch.nn.Module,
    p: System,
    terms: set[str],
    s: torch.Tensor,
    u_c: torch.Tensor,
    s_plus: torch.Tensor,
    s_aux: torch.Tensor | None = None,
    P: torch.Tensor | None = None,
    l2_scale: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """:func:`loss_terms` for any set of :data:`TERMS` (an ensemble of loss sets computes the
    union of its members' terms, L3 beside L3~ included), in the order of :data:`TERMS`.

    The batches may carry leading axes: ``s`` (..., n, nx) and ``s_aux`` (..., n_aux, nx) with
    ``model`` mapping (..., rows, nx) to (..., rows, nu) give terms of shape (...,).
    """
    n = s.shape[-2]
    with_aux = bool(terms & {"L3~", "L4~"}) and s_aux is not None and s_aux.shape[-2] > 0
    s_all = torch.cat([s, s_aux], -2) if with_aux else s
    u_all = model(s_all)
    out: dict[str, torch.Tensor] = {}
    if "L1" in terms:
        out["L1"] = control_loss(u_all[..., :n, :], u_c)
    if terms == {"L1"}:
        return out
    sp_all = euler_step(s_all, u_all, p)
    if "L2" in terms:
        out["L2"] = dynamics_loss(sp_all[..., :n, :], s_plus, l2_scale)
    for name in ("L3", "L3~"):
        if name in terms:
            if P is None:
                raise ValueError(f"{name} needs a Lyapunov profile P")
            k = None if name == "L3~" else n
            out[name] = lyapunov_loss(s_all[..., :k, :], sp_all[..., :k, :], P)
    for name in ("L4", "L4~"):
        if name in terms:
            out[name] = feasibility_loss(sp_all[..., : None if name == "L4~" else n, :], p)
    return out


def total_loss(ls: LossSet, terms: dict[str, torch.Tensor]) -> torch.Tensor:
    return sum(ls.weight(k) * v for k, v in terms.items())  # type: ignore[return-value]
