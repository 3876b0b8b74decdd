"""A plant's state augmented with the constant disturbance an offset-free MPC estimates.

``learner.inputs=disturbance`` trains a surrogate of the offset-free expert
(``expert=offset_free``) on the state ``z = (s, d)``: the measured state and the estimate
``d_hat`` of a constant acceleration on each velocity state, ``s' = f(s, u) + E d``, ``d' = 0``.
:class:`DisturbanceAugmented` is that model written as a :class:`~pimpcs.systems.base.System`,
so everything generic over systems serves it unchanged: D's rollouts (the plant of a rollout
is the disturbed model with ``d`` drawn per trajectory, the expert solves with ``d`` known),
the fit of ``P`` and the auxiliary states on ``z``, L2-L4's successor ``(F(s, u, d), d)``, the
compiled training step, and every export (TorchScript, ONNX, C, the safety filter's check),
whose input is ``z``. At run time the observer of :mod:`pimpcs.expert.estimation` supplies
``d_hat`` from the measured states (:class:`~pimpcs.expert.estimation.ObservedPolicy`); the
plant the evaluation simulates is :attr:`DisturbanceAugmented.base`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pimpcs.systems.base import System, array_kind


def disturbance_matrix(system: System) -> np.ndarray:
    """``E`` (nx, nd): where the disturbance enters, one column per velocity state."""
    idx = tuple(system.velocity_states)
    if not idx:
        raise ValueError(
            f"the disturbance model: {system.name} declares no velocity_states (the states "
            "whose derivatives carry the estimated disturbance)"
        )
    E = np.zeros((system.nx, len(idx)))
    E[list(idx), range(len(idx))] = 1.0
    return E


def _from_base(name: str) -> Any:
    """A read-only attribute that is the base plant's ``name``."""
    return property(lambda self: getattr(self.base, name), doc=f"The base plant's ``{name}``.")


def _placeholder() -> System:
    raise TypeError("DisturbanceAugmented needs base=<a System>")


@dataclass(frozen=True)
class DisturbanceAugmented(System):
    """``z = (s, d)`` of ``base`` with ``d`` the constant acceleration on its velocity states.

    ``bound`` (one per velocity state, > 0): D's disturbances are drawn from the box
    ``|d_i| <= bound_i`` (:attr:`start_box`); the states keep the plant's constraints and goal,
    the disturbance is free.
    """

    base: System = field(default_factory=_placeholder)
    bound: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        nd = len(self.base.velocity_states)
        E = disturbance_matrix(self.base)  # raises where the plant declares no velocity states
        if len(self.bound) != nd or any(not (b > 0) for b in self.bound):
            names = [self.base.state_names[i] for i in self.base.velocity_states]
            raise ValueError(
                f"learner.disturbance_bound={list(self.bound)} must hold {nd} positive values "
                f"(one per velocity state of {self.base.name}: {names})"
            )
        object.__setattr__(self, "dt_c", self.base.dt_c)
        object.__setattr__(self, "_E", E)

    # ---- the base plant's, unchanged: names of inputs and forces, MPC weights, what the
    # metrics and plots read, the input and its limits (the same control law)
    input_names = _from_base("input_names")
    disturbance_names = _from_base("disturbance_names")
    default_q = _from_base("default_q")
    default_r = _from_base("default_r")
    error_components = _from_base("error_components")
    plot_components = _from_base("plot_components")
    plot_series = _from_base("plot_series")
    u_e = _from_base("u_e")
    u_lower = _from_base("u_lower")
    u_upper = _from_base("u_upper")

    # ---- names and sizes ----------------------------------------------------------------
    @property
    def name(self) -> str:  # type: ignore[override]
        return f"{self.base.name}+disturbance"

    @property
    def nd(self) -> int:
        return len(self.bound)

    @property
    def disturbance_state_names(self) -> tuple[str, ...]:
        return tuple(f"d_{self.base.state_names[i]}" for i in self.base.velocity_states)

    @property
    def state_names(self) -> tuple[str, ...]:  # type: ignore[override]
        return tuple(self.base.state_names) + self.disturbance_state_names

    @property
    def ode(self) -> str:  # type: ignore[override]
        return (
            f"{self.base.ode}; plus E d on the velocity states {list(self.base.velocity_states)} "
            "with d' = 0 (the constant disturbance the offset-free MPC estimates)"
        )

    # ---- the model ----------------------------------------------------------------------
    def f(self, s: Any, u: Any, w: Any = None, q: Any = None) -> Any:
        nx = self.base.nx
        kind = array_kind(s)
        if kind == "casadi":
            # casadi and torch are imported where used: importing this module does not load them
            # (docs/development.md, Imports)
            import casadi as ca

            xdot = self.base.f(s[:nx], u, w, q) + ca.DM(self._E) @ s[nx:]
            return ca.vertcat(xdot, ca.DM.zeros(self.nd))
        x, d = s[..., :nx], s[..., nx:]
        if kind == "torch":
            import torch

            E = torch.as_tensor(self._E.T, dtype=s.dtype)
            return torch.cat([self.base.f(x, u, w, q) + d @ E, torch.zeros_like(d)], -1)
        x, d = np.asarray(x), np.asarray(d)
        return np.concatenate([self.base.f(x, u, w, q) + d @ self._E.T, np.zeros_like(d)], -1)

    def _free(self, a: np.ndarray, v: float) -> np.ndarray:
        return np.concatenate([np.asarray(a, dtype=float), np.full(self.nd, v)])

    @property
    def state_lower(self) -> np.ndarray:
        return self._free(self.base.state_lower, -np.inf)

    @property
    def state_upper(self) -> np.ndarray:
        return self._free(self.base.state_upper, np.inf)

    @property
    def goal_lower(self) -> np.ndarray:
        return self._free(self.base.goal_lower, -np.inf)

    @property
    def goal_upper(self) -> np.ndarray:
        return self._free(self.base.goal_upper, np.inf)

    def _with_bound(self, box: tuple) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """A box of the plant's states times the disturbance box ``|d_i| <= bound_i``."""
        lo, hi = box
        return tuple(lo) + tuple(-b for b in self.bound), tuple(hi) + tuple(self.bound)

    @property
    def start_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return self._with_bound(self.base.start_box)

    @property
    def ood_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return self._with_bound(self.base.ood_box)

    @property
    def test_cases(self) -> tuple[tuple[float, ...], ...]:
        return tuple(tuple(c) + (0.0,) * self.nd for c in self.base.test_cases)

    @property
    def aux_halfwidth(self) -> tuple[float, ...]:
        # the auxiliary box around the origin: the plant's, and a tenth of D's disturbance box
        return tuple(self.base.aux_halfwidth) + tuple(0.1 * b for b in self.bound)

    def lost(self, s: np.ndarray) -> np.ndarray:
        return self.base.lost(np.asarray(s)[..., : self.base.nx])

    @property
    def K(self) -> np.ndarray:
        return np.hstack([self.base.K, np.zeros((self.base.nu, self.nd))])

    def scaled(self, theta: Any) -> Any:
        raise NotImplementedError(
            "a perturbed plant is the base system's: simulate DisturbanceAugmented.base"
        )

    def system_dict(self) -> dict[str, Any]:
        out = super().system_dict()
        out["base"] = self.base.system_dict()
        out["observer"] = {
            "inputs": list(self.disturbance_state_names),
            "meaning": (
                "the controller's input is z = (s, d_hat): the state and the estimate of a "
                "constant acceleration on each velocity state "
                f"{[self.base.state_names[i] for i in self.base.velocity_states]}, produced "
                "at run time by pimpcs.expert.estimation.Estimator (d_hat <- d_hat + gain * "
                "pinv(dF/dd) (y_k - F(y_{k-1}, u_{k-1}, d_hat))) from the measured states"
            ),
            "bound": list(self.bound),
        }
        return out


def plant(system: System) -> System:
    """The plant a system's controller acts on: the base of an augmented system, else itself."""
    return system.base if isinstance(system, DisturbanceAugmented) else system
