"""The system interface: one object per plant that every other layer reads.

A plant is a frozen dataclass of its parameters (so it hashes, compares and keys caches) that
subclasses :class:`System` and declares, once:

- names and sizes: ``state_names``, ``input_names``, ``disturbance_names`` (axes of an external
  force a scenario may apply; may be empty);
- the vector field :meth:`System.f` written with the backend helpers of this module, so that one
  expression serves numpy (the simulator), torch (the losses) and CasADi (the MPC);
- the control law ``u = sat(u_e + K s + u_c)``: equilibrium input :attr:`System.u_e`, an optional
  fixed stabilizer :attr:`System.K` (zero by default) and the input limits;
- state constraints as a box ``state_lower <= s <= state_upper`` (``+-inf`` where free): the
  hinge of :func:`constraint_values` is L4 / L4~, the expert tightens it, the metrics call a run
  *safe* when it never leaves it;
- the goal set that defines success (a box ``goal_lower <= s <= goal_upper``) and the components
  whose distance to the origin is the final and tracking error;
- defaults the configs may override: MPC weights, the initial-state boxes of the nominal and OOD
  scenarios, the two plotted test cases, which perturbations make sense, what the plots show.

The equilibrium is the origin with input ``u_e``: every system is written in coordinates in
which the goal state is ``s = 0``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from functools import cached_property, lru_cache
from types import SimpleNamespace
from typing import Any, ClassVar

import numpy as np
import scipy.linalg

# --------------------------------------------------------------------------------------------
# Backend helpers: the vector fields are written with these so one expression serves all three.


def backend(s: Any) -> tuple[Any, Any, Any, Any]:
    """``(sin, cos, component getter, stacker)`` for numpy arrays, torch tensors or CasADi."""
    mod = type(s).__module__
    if mod.startswith("torch"):
        # casadi and torch are imported where used: importing this module does not load them
        # (docs/development.md, Imports)
        import torch

        return torch.sin, torch.cos, (lambda a, i: a[..., i]), (lambda xs: torch.stack(xs, -1))
    if mod.startswith("casadi"):
        import casadi as ca

        return ca.sin, ca.cos, (lambda a, i: a[i]), (lambda xs: ca.vertcat(*xs))
    return np.sin, np.cos, (lambda a, i: a[..., i]), (lambda xs: np.stack(xs, -1))


def quadratic_form(s: Any, P: Any) -> Any:
    """``s' P s`` over the leading axes, for numpy arrays and torch tensors (a CasADi column
    ``s``: the scalar): the Lyapunov profile ``V`` of the L3 terms, the safety filter, the
    metrics and the compiled training step.

    Written as ``((s @ P) * s).sum(-1)``: in torch the backward of the equivalent ``einsum``
    costs ~3x as much on a stacked ensemble's (M, B, nx) batches (2.7 vs 0.95 ms, 25 members).
    """
    if array_kind(s) == "casadi":
        import casadi as ca

        return ca.bilin(P, s, s)
    return ((s @ P) * s).sum(-1)


def array_kind(x: Any) -> str:
    """``"torch"``, ``"casadi"`` or ``"np"``: which backend an expression belongs to."""
    mod = type(x).__module__
    return "torch" if mod.startswith("torch") else "casadi" if mod.startswith("casadi") else "np"


@dataclass(frozen=True)
class System:
    """Base class of every plant (subclasses are frozen dataclasses of their parameters)."""

    name: ClassVar[str] = "system"
    state_names: ClassVar[tuple[str, ...]] = ()
    state_units: ClassVar[tuple[str, ...]] = ()  # each state's unit (plots' axes), may be ()
    input_names: ClassVar[tuple[str, ...]] = ()
    disturbance_names: ClassVar[tuple[str, ...]] = ()  # external force axes (wind), may be ()
    mismatch_params: ClassVar[tuple[str, ...]] = ()  # parameters a mismatch scenario may scale
    # the velocity states, whose derivatives carry the disturbance an offset-free MPC estimates
    # (pimpcs.expert.estimation); () = the system has no disturbance model
    velocity_states: ClassVar[tuple[int, ...]] = ()
    ode: ClassVar[str] = ""  # the vector field in words, for system.json
    # MPC stage weights on s and u_c when the expert config leaves them null
    default_q: ClassVar[tuple[float, ...]] = ()
    default_r: ClassVar[tuple[float, ...]] = ()
    # components whose distance to the origin is the final / tracking error
    error_components: ClassVar[tuple[int, ...]] = (0,)
    # what the plots show: the phase plane (horizontal, vertical) and the time series
    plot_components: ClassVar[tuple[int, int]] = (0, 1)
    plot_series: ClassVar[tuple[int, ...]] = (0, 1)

    dt_c: float = 0.05  # s, zero-order-hold control period (subclasses redeclare it)

    # ---- sizes --------------------------------------------------------------------------
    @property
    def nx(self) -> int:
        return len(self.state_names)

    @property
    def nu(self) -> int:
        return len(self.input_names)

    @property
    def nw(self) -> int:
        return len(self.disturbance_names)

    # ---- to be provided by a plant ------------------------------------------------------
    def f(self, s: Any, u: Any, w: Any = None, q: Any = None) -> Any:
        """``ds/dt`` for the total input ``u``, batched over leading axes (numpy/torch) or on
        column vectors (CasADi). ``w``: external force (``nw`` axes) only the simulated plant
        feels; ``q``: the parameters to use (default ``self``; a mismatch scenario passes
        scaled ones)."""
        raise NotImplementedError

    @property
    def u_e(self) -> np.ndarray:
        """Equilibrium input at the origin, (nu,)."""
        raise NotImplementedError

    @property
    def u_lower(self) -> np.ndarray:
        return np.full(self.nu, -np.inf)

    @property
    def u_upper(self) -> np.ndarray:
        return np.full(self.nu, np.inf)

    @property
    def state_lower(self) -> np.ndarray:
        return np.full(self.nx, -np.inf)

    @property
    def state_upper(self) -> np.ndarray:
        return np.full(self.nx, np.inf)

    @property
    def goal_lower(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def goal_upper(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def start_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Default initial-state box ``(low, high)`` of the data and the nominal scenario."""
        raise NotImplementedError

    @property
    def ood_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Default box from which out-of-distribution starts are drawn (outside the hull of D)."""
        raise NotImplementedError

    @property
    def test_cases(self) -> tuple[tuple[float, ...], ...]:
        """The two starts the evaluation plots."""
        lo, hi = self.start_box
        return (tuple(hi), tuple((a + b) / 2 for a, b in zip(lo, hi)))

    @property
    def aux_halfwidth(self) -> tuple[float, ...]:
        """Half-widths of the auxiliary box around the origin (L3~ / L4~)."""
        return tuple(0.1 for _ in range(self.nx))

    def lost(self, s: np.ndarray) -> np.ndarray:
        """(B,) True where control is lost for good (e.g. flipped): the simulator cuts the
        input (``u = 0``) and lets the plant evolve; default: never."""
        return np.zeros(np.shape(s)[:-1], dtype=bool)

    # ---- derived, generic ---------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """Fixed stabilizer gain (nu, nx): ``u = u_e + K s + u_c``; zero unless a plant has one."""
        return np.zeros((self.nu, self.nx))

    @cached_property
    def linear(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous-time linearisation ``(A, B)`` at the origin and ``u_e`` (CasADi Jacobians)."""
        import casadi as ca

        s, u = ca.SX.sym("s", self.nx), ca.SX.sym("u", self.nu)
        fx = self.f(s, u)
        F = ca.Function("lin", [s, u], [ca.jacobian(fx, s), ca.jacobian(fx, u)])
        A, B = F(np.zeros(self.nx), self.u_e)
        return np.array(A), np.array(B)

    @cached_property
    def linear_discrete(self) -> tuple[np.ndarray, np.ndarray]:
        """Zero-order-hold discretisation of :attr:`linear` at ``dt_c``."""
        A, B = self.linear
        n, m = self.nx, self.nu
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:] = A, B
        E = scipy.linalg.expm(M * self.dt_c)
        return E[:n, :n], E[:n, n:]

    def scaled(self, theta: Any) -> Any:
        """The parameters with ``mismatch_params`` multiplied by ``theta`` (any backend)."""
        q = {f.name: getattr(self, f.name) for f in fields(self)}
        for i, name in enumerate(self.mismatch_params):
            q[name] = q[name] * theta[i]
        return SimpleNamespace(**q)

    def in_goal(self, states: np.ndarray) -> np.ndarray:
        """(...) True where a state lies in the goal box."""
        s = np.asarray(states)
        return ((s >= self.goal_lower) & (s <= self.goal_upper)).all(-1)

    def error(self, states: np.ndarray) -> np.ndarray:
        """Distance of the :attr:`error_components` to the origin, (...)."""
        return np.linalg.norm(np.asarray(states)[..., list(self.error_components)], axis=-1)

    def goal_corners(self) -> np.ndarray:
        """The corners of the goal box at rest (free components 0): where ``V`` is largest on it
        when ``V`` is convex."""
        lo, hi = self.goal_lower, self.goal_upper
        dims = [i for i in range(self.nx) if np.isfinite(lo[i]) or np.isfinite(hi[i])]
        out = np.zeros((2 ** len(dims), self.nx))
        for k in range(len(out)):
            for j, i in enumerate(dims):
                v = hi[i] if (k >> j) & 1 else lo[i]
                out[k, i] = v if np.isfinite(v) else 0.0
        return out

    def system_dict(self) -> dict[str, Any]:
        """What a user needs to re-simulate any exported controller of this plant
        (``system.json``): names, sizes, parameters, limits, constraints, the goal, the
        control law and the vector field as a serialised CasADi function."""
        import casadi as ca

        def vec(a: np.ndarray) -> list[float | None]:
            return [float(v) if np.isfinite(v) else None for v in np.asarray(a, float)]

        s, u = ca.SX.sym("s", self.nx), ca.SX.sym("u", self.nu)
        w = ca.SX.sym("w", self.nw)
        fx = self.f(s, u, w if self.nw else None)
        F = ca.Function("f", [s, u, w], [fx], ["s", "u", "w"], ["sdot"])
        return {
            "format": 2,
            "model": self.name,
            "class": f"{type(self).__module__}:{type(self).__qualname__}",
            "state": list(self.state_names),
            "input": list(self.input_names),
            "disturbance": list(self.disturbance_names),
            "nx": self.nx,
            "nu": self.nu,
            "dt_c": self.dt_c,
            "params": asdict(self),
            "u_e": self.u_e.tolist(),
            "K": self.K.tolist(),
            "u_lower": vec(self.u_lower),
            "u_upper": vec(self.u_upper),
            "state_lower": vec(self.state_lower),
            "state_upper": vec(self.state_upper),
            "goal_lower": vec(self.goal_lower),
            "goal_upper": vec(self.goal_upper),
            "control_law": "u = clip(u_e + K @ s + u_c, u_lower, u_upper), held for dt_c",
            "ode": self.ode,
            "f_casadi": F.serialize(),
            "f_signature": "sdot = f(s[nx], u[nu], w[nw]) (casadi.Function.deserialize)",
        }

    def write_system_json(self, path: Any) -> None:
        with open(path, "w") as fh:
            json.dump(self.system_dict(), fh, indent=2)


# --------------------------------------------------------------------------------------------
# The control law and integrators, generic over systems and backends.


@lru_cache(maxsize=64)
def _torch_consts(system: System, dtype: Any) -> tuple[Any, ...]:
    """``K'``, ``u_e`` and the input limits as torch tensors, built once per (system, dtype)."""
    import torch

    def t(a: np.ndarray) -> Any:
        return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)

    return t(system.K.T), t(system.u_e), t(system.u_lower), t(system.u_upper)


def total_input(s: Any, u_c: Any, system: System) -> Any:
    """``u = u_e + K s + u_c`` (unsaturated), for any backend."""
    k = array_kind(s)
    if k == "casadi":
        import casadi as ca

        return ca.DM(system.u_e) + ca.DM(system.K) @ s + u_c
    if k == "torch":
        import torch

        K, u_e, _, _ = _torch_consts(system, s.dtype)
        return torch.addmm(u_e + u_c, s, K) if s.dim() == 2 else u_e + s @ K + u_c
    return system.u_e + s @ system.K.T + u_c


def saturate(u: Any, system: System) -> Any:
    """The input limits ``clip(u, u_lower, u_upper)`` the plant applies, for any backend.

    In torch it is a straight-through clamp: the forward value is exactly the plant's clip, so
    the losses predict the successor the plant produces, while the gradient passes as if
    unclamped (an exact clamp has zero gradient once an input saturates, so a network driving
    an input past its limit would get no signal from L2/L3/L4 pulling it back).
    """
    k = array_kind(u)
    if k == "torch":
        _, _, lo, hi = _torch_consts(system, u.dtype)
        return u + (u.clamp(lo, hi) - u).detach()
    if k == "casadi":
        import casadi as ca

        lo = np.nan_to_num(system.u_lower, neginf=-1e300)
        hi = np.nan_to_num(system.u_upper, posinf=1e300)
        return ca.fmin(ca.fmax(u, ca.DM(lo)), ca.DM(hi))
    return np.clip(u, system.u_lower, system.u_upper)


def rk4(s: Any, u: Any, system: System, h: float, w: Any = None, q: Any = None) -> Any:
    """One classical Runge-Kutta step of length ``h`` with ``u`` (and force ``w``) held."""
    k1 = system.f(s, u, w, q)
    k2 = system.f(s + 0.5 * h * k1, u, w, q)
    k3 = system.f(s + 0.5 * h * k2, u, w, q)
    k4 = system.f(s + h * k3, u, w, q)
    return s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def euler_step(s: Any, u_c: Any, system: System) -> Any:
    """The paper's one-step Euler prediction ``s + dt_c f(s, sat(u_e + K s + u_c))`` (eq. 4).

    The input is saturated to its limits as in the plant (the paper leaves it unsaturated, so
    L2-L4 would predict successors the plant can never produce).
    """
    return euler_successor(s, saturate(total_input(s, u_c, system), system), system)


def euler_successor(s: Any, u: Any, system: System) -> Any:
    """``s + dt_c f(s, u)`` for the applied input ``u``: :func:`euler_step` once ``u`` is known
    (the compiled training step differentiates it with respect to ``u``)."""
    return s + system.dt_c * system.f(s, u)


def _bounds(system: System) -> tuple[list[int], list[float], list[int], list[float]]:
    lo, hi = system.state_lower, system.state_upper
    il = [i for i in range(system.nx) if np.isfinite(lo[i])]
    iu = [i for i in range(system.nx) if np.isfinite(hi[i])]
    return il, [float(lo[i]) for i in il], iu, [float(hi[i]) for i in iu]


def n_constraints(system: System) -> int:
    il, _, iu, _ = _bounds(system)
    return len(il) + len(iu)


def constraint_values(s: Any, system: System) -> Any:
    """``g(s)`` (..., n_constraints) with ``g <= 0`` feasible: ``lower - s_i`` for each finite
    lower bound, ``s_i - upper`` for each finite upper bound (numpy, torch; a CasADi column)."""
    il, lo, iu, hi = _bounds(system)
    kind = array_kind(s)
    if kind == "np":
        s = np.asarray(s)
    _, _, c, stack = backend(s)
    parts = [lo_i - c(s, i) for i, lo_i in zip(il, lo)]
    parts += [c(s, i) - hi_i for i, hi_i in zip(iu, hi)]
    if parts:
        return stack(parts)
    if kind == "casadi":
        import casadi as ca

        return ca.SX(0, 1)
    return s[..., :0] if kind == "torch" else np.zeros((*s.shape[:-1], 0))


def violation(s: np.ndarray, system: System) -> np.ndarray:
    """(...) the largest constraint value (positive: outside the constraint box)."""
    g = constraint_values(s, system)
    if g.shape[-1] == 0:
        return np.zeros(g.shape[:-1])
    return g.max(-1)


def satisfied(s: np.ndarray, system: System) -> np.ndarray:
    """(...) True where a state satisfies every state constraint."""
    return violation(s, system) <= 0


def project(s: np.ndarray, system: System) -> np.ndarray:
    """The nearest state in the constraint box (componentwise clip)."""
    return np.clip(s, system.state_lower, system.state_upper)


def check_length(key: str, value: Any, n: int, what: str) -> None:
    """Raise a ``ValueError`` naming ``key`` when a per-component setting has the wrong size."""
    if value is not None and len(value) != n:
        raise ValueError(f"{key}={list(value)} must have {n} entries ({what})")
