"""The four PI-MPCS loss terms, each defined once (torch, differentiable).

- L1  control:   mean_i ||u_c,i - h(s_i)||^2 over D
- L2  dynamics:  mean_i ||s+_i - s^+_i||^2 over D, with the Euler prediction
                 ``s^+ = s + dt_c f(s, u_e + K s + h(s))`` (paper eq. 4)
- L3  Lyapunov:  mean max(V(s^+) - V(s), 0)^2 over the states of D (L3) or D plus the
                 auxiliary states (L3~)
- L4  feasibility: mean max(-y^+, 0)^2 over D (L4) or D plus auxiliary states (L4~). The
                 paper prints ``max(y^+, 0)``, which would penalise flying; its text says the
                 term discourages negative heights, which is what this is.

Each term also has forms that can act where the paper's cannot (:class:`LossForms`, config
group ``loss_forms``: ``paper`` reproduces the paper, ``acting`` is the default):

- successor ``rk4``: one RK4 step of the nominal model instead of the Euler step. With Euler a
  position's successor ``y + dt ydot`` does not depend on the control, so the paper's L4 on a
  position constraint has exactly zero gradient; with RK4 it moves with ``dt^2/2 ydotdot``.
- L2 ``matched``: ``||s^+(h(s)) - s^+(u_c)||^2``, the nominal model's successor under the
  network against its successor under the expert's action: zero at perfect imitation, where
  the paper's form keeps the Euler-vs-plant mismatch as a floor the network cannot change.
- L3 ``ratio``: ``max(V(s^+) / (V(s) + eps tr P) - (1 - margin), 0)^2``: invariant to P's
  scale (P is fitted only up to one), with the decrease margin the fit required.
- L1 ``jacobian`` (a control): ``||S^-1 J (h(s) - u_c)||^2`` with ``J = d s^+ /
  d v`` the input Jacobian of the successor (the chosen one: Euler or RK4) at the expert's
  applied input ``v_e = sat(u_e + K s + u_c)`` and ``S`` the L2 scaling (``train.l2_scaling``),
  ``J`` held fixed (no gradient). It is the matched L2's metric without the model's prediction
  of the network's action: to first order in ``h - u_c`` the matched L2 *is* this re-weighted
  L1, exactly so for a plant linear in the input inside its limits (``tests/test_loss_forms.py``
  checks equality on a linear plant and agreement to second order on the default plant). A verdict
  "L2 helps" that this control matches is "a better imitation metric", not physics.
- L4 ``cbf``: the discrete-time barrier condition ``b(s^+) >= (1 - gamma) b(s)`` with
  ``b = -g(s + tau f(s, u))`` (for ``y >= 0``: ``b = y + tau ydot``), a condition on the next
  velocity and so on the control.

Squared errors are summed over components and averaged over samples. Every term is the mean
over the samples of a per-row value (``row_*``); the row values reduce over the last axis only,
so the same definitions serve one network on a batch (B, nx), a stacked ensemble on its
members' batches (M, B, nx), one value per member, and CasADi column vectors (one row, the
compiled training step of :mod:`pimpcs.learn.compiled` generates its C from them).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from pimpcs.systems.base import (
    System,
    array_kind,
    constraint_values,
    euler_successor,
    quadratic_form,
    rk4,
    saturate,
    total_input,
)
from pimpcs.util.schema import setting, validate

TERMS = ("L1", "L2", "L3", "L3~", "L4", "L4~")


def term_label(term: str) -> str:
    """A loss term's one name wherever a person reads it (tags, parameters, metrics, reports,
    plots, docs): ``L3~`` -> ``L3_aux`` (MLflow's metric names cannot hold ``~``)."""
    return term.replace("~", "_aux")


def term_from_label(name: str) -> str:
    """The term a name means, either spelling: ``L3_aux`` or ``L3~`` -> ``L3~``."""
    return name[: -len("_aux")] + "~" if name.endswith("_aux") else name


@dataclass(frozen=True)
class LossForms:
    """Which form of each term (see the module's docstring); the defaults are the paper's."""

    l1: str = setting("plain", choices=("plain", "jacobian"))  # jacobian: the matched-L2 metric
    successor: str = setting("euler", choices=("euler", "rk4"))  # the prediction s^+
    l2: str = setting("paper", choices=("paper", "matched"))
    l3: str = setting("paper", choices=("paper", "ratio"))
    l3_margin: float = setting(0.0, ge=0, lt=1)  # ratio: required decrease per step
    l3_eps: float = setting(1e-4, gt=0)  # ratio: V(s) + eps tr(P), bounded near the origin
    l4: str = setting("paper", choices=("paper", "cbf"))
    cbf_tau: float = setting(0.5, gt=0)  # cbf: look-ahead time of b (s)
    cbf_gamma: float = setting(0.1, gt=0, le=1)  # cbf: allowed decrease of b per step

    def __post_init__(self) -> None:
        validate(self, "loss_forms")

    @property
    def is_paper(self) -> bool:
        forms = (self.l1, self.successor, self.l2, self.l3, self.l4)
        return forms == ("plain", "euler", "paper", "paper", "paper")

    @property
    def label(self) -> str:
        """``paper``, or ``successor/l2/l3/l4`` (e.g. ``rk4/matched/ratio/cbf``; with the
        Jacobian-weighted L1, ``l1=jacobian/`` before it): a run's tag."""
        if self.is_paper:
            return "paper"
        tail = f"{self.successor}/{self.l2}/{self.l3}/{self.l4}"
        return f"l1=jacobian/{tail}" if self.l1 == "jacobian" else tail


PAPER_FORMS = LossForms()


@dataclass(frozen=True)
class Weights:
    """``w1 L1 + w2 L2 + w3 L3 + w4 L4`` (the paper's 1, 1000, 1, 100); a term is used only if
    the loss set names it. The one declaration of the defaults and their ranges
    (``conf/config.yaml`` repeats the values for Hydra; tests/test_configs.py holds them equal)."""

    w1: float = setting(1.0, ge=0)
    w2: float = setting(1000.0, ge=0)
    w3: float = setting(1.0, ge=0)
    w4: float = setting(100.0, ge=0)

    def __post_init__(self) -> None:
        validate(self, "weights")


_WEIGHTS = Weights()


@dataclass(frozen=True)
class LossSet:
    """Which terms are on (names from :data:`TERMS`) and the weights ``w1..w4``
    (:class:`Weights`: their defaults and ranges)."""

    name: str
    terms: tuple[str, ...]
    w1: float = _WEIGHTS.w1
    w2: float = _WEIGHTS.w2
    w3: float = _WEIGHTS.w3
    w4: float = _WEIGHTS.w4
    forms: LossForms = field(default_factory=LossForms)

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
        Weights(self.w1, self.w2, self.w3, self.w4)  # their ranges, declared on Weights
        object.__setattr__(self, "terms", tuple(self.terms))
        if all(self.weight(t) == 0 for t in self.terms):
            used = sorted({"w" + t[1] for t in self.terms})
            raise ValueError(
                f"weights {', '.join(f'{w}=0' for w in used)} are invalid for "
                f"loss_set={self.name} (terms {list(self.terms)}): every term it trains on has "
                f"weight 0, so the network would stay untrained; give at least one of them a "
                f"weight > 0"
            )

    @property
    def uses_aux(self) -> bool:
        return "L3~" in self.terms or "L4~" in self.terms

    @property
    def needs_P(self) -> bool:
        return "L3" in self.terms or "L3~" in self.terms

    def weight(self, term: str) -> float:
        return getattr(self, "w" + term[1])


def _sumsq(x):
    if array_kind(x) == "casadi":  # a CasADi column is one row
        # casadi is imported where used: importing this module does not load it
        # (docs/development.md, Imports)
        import casadi as ca

        return ca.sumsqr(x)
    return (x**2).sum(-1)


def _hinge(x):
    if array_kind(x) == "casadi":
        import casadi as ca

        return ca.fmax(x, 0)
    return torch.relu(x)


def row_control(u_hat, u_c):
    """L1 of each row: ``||u_c - u_hat||^2``."""
    return _sumsq(u_c - u_hat)


def input_jacobian(s, v, system: System, forms: LossForms):
    """``J = d s^+ / d v`` of the successor (:func:`successor`, the chosen form) at ``(s, v)``:
    (..., nx, nu) in torch (forward-mode, one pass per input, no gradient kept), an nx x nu
    expression in CasADi."""
    if array_kind(s) == "casadi":
        import casadi as ca

        vs = ca.SX.sym("v_jac", system.nu)
        return ca.substitute(ca.jacobian(successor(s, vs, system, forms), vs), vs, v)
    s, v = s.detach(), v.detach()
    cols = []
    for k in range(system.nu):
        e = torch.zeros_like(v)
        e[..., k] = 1.0
        cols.append(torch.func.jvp(lambda x: successor(s, x, system, forms), (v,), (e,))[1])
    return torch.stack(cols, -1)


def row_control_jacobian(u_hat, u_c, J, scale=None):
    """L1 ``jacobian`` of each row: ``||S^-1 J (u_hat - u_c)||^2`` (``J`` from
    :func:`input_jacobian`, ``scale`` the L2 scaling ``S``, None: physical units)."""
    if array_kind(u_hat) == "casadi":
        import casadi as ca

        r = ca.mtimes(J, u_hat - u_c)
    else:
        r = (J @ (u_hat - u_c)[..., None])[..., 0]
    if scale is not None:
        r = r / scale
    return _sumsq(r)


def row_dynamics(s_hat_plus, s_plus, scale=None):
    """L2 of each row: ``||(s+ - s^+) / scale||^2`` (``scale`` None: physical units). The
    ``matched`` form passes the model's successor under the expert's action as ``s_plus``."""
    r = s_plus - s_hat_plus
    if scale is not None:
        r = r / scale
    return _sumsq(r)


def row_lyapunov(s, s_hat_plus, P):
    """L3 of each row: ``max(V(s^+) - V(s), 0)^2``."""
    return _hinge(quadratic_form(s_hat_plus, P) - quadratic_form(s, P)) ** 2


def _trace(P):
    if array_kind(P) == "casadi":
        import casadi as ca

        return ca.trace(P)
    return P.diagonal(dim1=-2, dim2=-1).sum(-1)


def row_lyapunov_ratio(s, s_hat_plus, P, margin: float, eps: float):
    """L3 ``ratio`` of each row: ``max(V(s^+) / (V(s) + eps tr P) - (1 - margin), 0)^2``,
    unchanged when P is scaled."""
    ratio = quadratic_form(s_hat_plus, P) / (quadratic_form(s, P) + eps * _trace(P))
    return _hinge(ratio - (1.0 - margin)) ** 2


def row_feasibility(s_hat_plus, system: System):
    """L4 of each row: the squared hinge of the state constraints ``g(s^+) <= 0``, summed."""
    return _sumsq(_hinge(constraint_values(s_hat_plus, system)))


def barrier(s, v, system: System, tau: float):
    """``b(s) = -g(s + tau f(s, v))`` per constraint (>= 0 where the look-ahead is feasible)."""
    return -constraint_values(s + tau * system.f(s, v), system)


def row_barrier(s, s_hat_plus, v, system: System, tau: float, gamma: float):
    """L4 ``cbf`` of each row: ``|max((1 - gamma) b(s) - b(s^+), 0)|^2`` summed over the
    constraints (the discrete-time barrier condition ``b(s^+) >= (1 - gamma) b(s)``)."""
    b0, b1 = barrier(s, v, system, tau), barrier(s_hat_plus, v, system, tau)
    return _sumsq(_hinge((1.0 - gamma) * b0 - b1))


def successor(s, v, system: System, forms: LossForms):
    """The predicted successor under the applied (saturated) input ``v``: Euler (paper eq. 4)
    or one RK4 step of the nominal model."""
    if forms.successor == "rk4":
        return rk4(s, v, system, system.dt_c)
    return euler_successor(s, v, system)


def row_values(s, u_hat, v, u_c, s_plus, P, scale, system: System, forms: LossForms, bases):
    """The rows' ``[L1, L2, L3, L4]`` in the chosen forms (None where not in ``bases``, 0..3;
    ``u_c`` / ``s_plus`` None: auxiliary rows, L3 and L4 only). ``v`` is the applied input
    ``saturate(total_input(s, u_hat))``; torch and the compiled step both call this."""
    pred = successor(s, v, system, forms) if bases - {0} else None
    out = [None, None, None, None]
    v_e = None  # the expert's applied input (the matched L2 and the Jacobian-weighted L1)
    if u_c is not None and (forms.l2 == "matched" and 1 in bases or forms.l1 == "jacobian"):
        v_e = saturate(total_input(s, u_c, system), system)
    if 0 in bases and u_c is not None:
        if forms.l1 == "jacobian":
            J = input_jacobian(s, v_e, system, forms)
            out[0] = row_control_jacobian(u_hat, u_c, J, scale)
        else:
            out[0] = row_control(u_hat, u_c)
    if 1 in bases and u_c is not None:
        if forms.l2 == "matched":
            target = successor(s, v_e, system, forms)
            if array_kind(target) == "torch":
                target = target.detach()
        else:
            target = s_plus
        out[1] = row_dynamics(pred, target, scale)
    if 2 in bases:
        if forms.l3 == "ratio":
            out[2] = row_lyapunov_ratio(s, pred, P, forms.l3_margin, forms.l3_eps)
        else:
            out[2] = row_lyapunov(s, pred, P)
    if 3 in bases:
        if forms.l4 == "cbf":
            out[3] = row_barrier(s, pred, v, system, forms.cbf_tau, forms.cbf_gamma)
        else:
            out[3] = row_feasibility(pred, system)
    return out


HINGES = ("L3", "L3~", "L4", "L4~")  # terms whose rows are a hinge: active where > 0


def loss_terms(
    model: torch.nn.Module,
    system: System,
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
    return term_values(model, system, set(ls.terms), s, u_c, s_plus, s_aux, P, l2_scale, ls.forms)


def term_values(
    model: torch.nn.Module,
    system: System,
    terms: set[str],
    s: torch.Tensor,
    u_c: torch.Tensor,
    s_plus: torch.Tensor,
    s_aux: torch.Tensor | None = None,
    P: torch.Tensor | None = None,
    l2_scale: torch.Tensor | None = None,
    forms: LossForms = PAPER_FORMS,
) -> dict[str, torch.Tensor]:
    """:func:`loss_terms` for any set of :data:`TERMS` (an ensemble of loss sets computes the
    union of its members' terms, L3 beside L3~ included), in the order of :data:`TERMS`.

    The batches may carry leading axes: ``s`` (..., n, nx) and ``s_aux`` (..., n_aux, nx) with
    ``model`` mapping (..., rows, nx) to (..., rows, nu) give terms of shape (...,).
    """
    rows = term_rows(model, system, terms, s, u_c, s_plus, s_aux, P, l2_scale, forms)
    return {k: r.mean(-1) for k, r in rows.items()}


def term_rows(
    model: torch.nn.Module,
    system: System,
    terms: set[str],
    s: torch.Tensor,
    u_c: torch.Tensor,
    s_plus: torch.Tensor,
    s_aux: torch.Tensor | None = None,
    P: torch.Tensor | None = None,
    l2_scale: torch.Tensor | None = None,
    forms: LossForms = PAPER_FORMS,
) -> dict[str, torch.Tensor]:
    """The per-row values of :func:`term_values` (their means are the terms): (..., rows)."""
    n = s.shape[-2]
    with_aux = bool(terms & {"L3~", "L4~"}) and s_aux is not None and s_aux.shape[-2] > 0
    s_all = torch.cat([s, s_aux], -2) if with_aux else s
    u_all = model(s_all)
    out: dict[str, torch.Tensor] = {}
    if "L1" in terms and forms.l1 == "jacobian":
        out["L1"] = row_values(s, u_all[..., :n, :], None, u_c, s_plus, P, l2_scale, system,
                               forms, {0})[0]  # fmt: skip
    elif "L1" in terms:
        out["L1"] = row_control(u_all[..., :n, :], u_c)
    if terms == {"L1"}:
        return out
    if terms & {"L3", "L3~"} and P is None:
        raise ValueError(f"{sorted(terms & {'L3', 'L3~'})} need a Lyapunov profile P")
    v_all = saturate(total_input(s_all, u_all, system), system)
    # the rows of D (L2, L3, L4) and all rows (L3~, L4~); one prediction each
    on_d = {t for t in terms if not t.endswith("~")} - {"L1"}
    if on_d:
        k = {int(t[1]) - 1 for t in on_d}
        vals = row_values(s, u_all[..., :n, :], v_all[..., :n, :], u_c, s_plus, P, l2_scale,
                          system, forms, k)  # fmt: skip
        for t in on_d:
            out[t] = vals[int(t[1]) - 1]
    on_all = {t for t in terms if t.endswith("~")}
    if on_all:
        k = {int(t[1]) - 1 for t in on_all}
        vals = row_values(s_all, u_all, v_all, None, None, P, None, system, forms, k)
        for t in on_all:
            out[t] = vals[int(t[1]) - 1]
    return {t: out[t] for t in TERMS if t in out}


def total_loss(ls: LossSet, terms: dict[str, torch.Tensor]) -> torch.Tensor:
    return sum(ls.weight(k) * v for k, v in terms.items())  # type: ignore[return-value]
