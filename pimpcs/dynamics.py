"""Planar quadrotor of the paper, written once for numpy, torch and CasADi.

The state is ``s = [x, y, theta, xdot, ydot, thetadot]`` and the rotor thrusts are
``u = [u_R, u_L] = u_e + u_s + u_c``: hover thrust ``u_e``, a fixed linear stabilizer
``u_s = K s`` (zero gains on x and y) and the controller's correction ``u_c``.

:func:`f` is the only definition of the vector field. It dispatches on the array type so the
same expression serves the numpy simulator, the differentiable torch Euler step of the losses
and the symbolic CasADi model of the MPC.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
import scipy.linalg

from pimpcs.schema import setting, validate

NX = 6
NU = 2
STATE_NAMES = ("x", "y", "theta", "xdot", "ydot", "thetadot")


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical parameters, the stabilizer's LQR weights and the control period.

    Thrust limits are per rotor and apply to the *total* thrust ``u_e + u_s + u_c``: the
    simulator saturates to them (actuator limits) and the MPC constrains them.
    """

    m: float = setting(0.486, gt=0)  # kg
    L: float = setting(0.25, gt=0)  # m, half-length (rotor arm)
    J: float = setting(0.00383, gt=0)  # kg m^2
    g: float = setting(9.81, gt=0)  # m/s^2
    dt_c: float = setting(0.05, gt=0)  # s, zero-order-hold control period (20 Hz)
    u_min: float = setting(0.0, ge=0)  # N per rotor
    u_max_factor: float = setting(2.0, gt=0)  # u_max = u_max_factor * m * g per rotor
    # Discrete LQR weights of the stabilizer on [theta, xdot, ydot, thetadot] and its input.
    stab_q: tuple[float, ...] = setting((10.0, 1.0, 1.0, 0.5), gt=0, length=4)
    stab_r: float = setting(10.0, gt=0)

    def __post_init__(self) -> None:
        validate(self, "dynamics")
        if not self.u_min < self.u_max:
            raise ValueError(
                f"dynamics.u_min={self.u_min} must be below u_max = u_max_factor * m * g = "
                f"{self.u_max:g}"
            )

    @property
    def u_max(self) -> float:
        return self.u_max_factor * self.m * self.g

    @property
    def u_e(self) -> np.ndarray:
        """Hover thrust ``[mg/2, mg/2]``."""
        return np.full(NU, self.m * self.g / 2.0)

    @cached_property
    def linear(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous-time linearisation ``(A, B)`` at hover, for inputs ``u - u_e``."""
        A = np.zeros((NX, NX))
        A[0, 3] = A[1, 4] = A[2, 5] = 1.0
        A[3, 2] = -self.g
        B = np.zeros((NX, NU))
        B[4, :] = 1.0 / self.m
        B[5, :] = [self.L / self.J, -self.L / self.J]
        return A, B

    @cached_property
    def linear_discrete(self) -> tuple[np.ndarray, np.ndarray]:
        """Zero-order-hold discretisation of :attr:`linear` at ``dt_c``."""
        A, B = self.linear
        M = np.zeros((NX + NU, NX + NU))
        M[:NX, :NX] = A
        M[:NX, NX:] = B
        E = scipy.linalg.expm(M * self.dt_c)
        return E[:NX, :NX], E[:NX, NX:]

    @cached_property
    def K(self) -> np.ndarray:
        """Stabilizer gain (2x6): discrete LQR on [theta, xdot, ydot, thetadot], zero on x, y.

        It holds the drone level and at rest (hover) when ``u_c = 0``; position is left to the
        controller, as in the paper.
        """
        Ad, Bd = self.linear_discrete
        idx = [2, 3, 4, 5]
        Ar, Br = Ad[np.ix_(idx, idx)], Bd[idx, :]
        Q = np.diag(self.stab_q)
        R = self.stab_r * np.eye(NU)
        X = scipy.linalg.solve_discrete_are(Ar, Br, Q, R)
        Kr = np.linalg.solve(R + Br.T @ X @ Br, Br.T @ X @ Ar)
        K = np.zeros((NU, NX))
        K[:, idx] = -Kr
        return K

    def system_dict(self) -> dict[str, Any]:
        """The parameters a user needs to re-simulate the system (``system.json``)."""
        return {
            "model": "planar_quadrotor",
            "state": list(STATE_NAMES),
            "input": ["u_R", "u_L"],
            "m": self.m,
            "L": self.L,
            "J": self.J,
            "g": self.g,
            "dt_c": self.dt_c,
            "K": self.K.tolist(),
            "u_e": self.u_e.tolist(),
            "u_min": self.u_min,
            "u_max": self.u_max,
            "control_law": "u = clip(u_e + K @ s + u_c, u_min, u_max), held for dt_c",
            "ode": "xdd = -sin(th)(uR+uL)/m; ydd = cos(th)(uR+uL)/m - g; thdd = L(uR-uL)/J",
            "params": asdict(self),
        }

    def write_system_json(self, path: Any) -> None:
        with open(path, "w") as fh:
            json.dump(self.system_dict(), fh, indent=2)


def _backend(s: Any) -> tuple[Any, Any, Any, Any]:
    """(sin, cos, component getter, stacker) for numpy arrays, torch tensors or CasADi."""
    mod = type(s).__module__
    if mod.startswith("torch"):
        import torch

        return torch.sin, torch.cos, (lambda a, i: a[..., i]), (lambda xs: torch.stack(xs, -1))
    if mod.startswith("casadi"):
        import casadi as ca

        return ca.sin, ca.cos, (lambda a, i: a[i]), (lambda xs: ca.vertcat(*xs))
    return np.sin, np.cos, (lambda a, i: a[..., i]), (lambda xs: np.stack(xs, -1))


def f(s: Any, u: Any, p: QuadrotorParams, w: Any = None) -> Any:
    """State derivative ``ds/dt`` for total rotor thrusts ``u = [u_R, u_L]``.

    Batched over leading axes for numpy/torch (``s[..., 6]``, ``u[..., 2]``); column vectors
    for CasADi. ``w = [F_x, F_y]`` is an optional external force in N (wind), which only the
    simulated plant feels. ``p`` only needs ``m``, ``L``, ``J`` and ``g`` attributes, so the
    evaluation can pass per-episode (symbolic) parameters for model-mismatch scenarios. Note:
    the paper prints ``ydd = (cos(theta)(u_R+u_L) - g)/m``, which is dimensionally wrong (it
    subtracts an acceleration from a force); we use the Newton-Euler form
    ``cos(theta)(u_R+u_L)/m - g``.
    """
    sin, cos, c, stack = _backend(s)
    th = c(s, 2)
    thrust = c(u, 0) + c(u, 1)
    ax = -sin(th) * thrust / p.m
    ay = cos(th) * thrust / p.m - p.g
    if w is not None:
        ax = ax + c(w, 0) / p.m
        ay = ay + c(w, 1) / p.m
    return stack([c(s, 3), c(s, 4), c(s, 5), ax, ay, p.L * (c(u, 0) - c(u, 1)) / p.J])


def total_thrust(s: Any, u_c: Any, p: QuadrotorParams) -> Any:
    """``u = u_e + K s + u_c`` (unsaturated), for any backend."""
    mod = type(s).__module__
    if mod.startswith("casadi"):
        import casadi as ca

        return ca.DM(p.u_e) + ca.DM(p.K) @ s + u_c
    if mod.startswith("torch"):
        import torch

        K, u_e = _torch_consts(p, s.dtype)
        return torch.addmm(u_e + u_c, s, K) if s.dim() == 2 else u_e + s @ K + u_c
    return p.u_e + s @ p.K.T + u_c


@lru_cache(maxsize=16)
def _torch_consts(p: QuadrotorParams, dtype: Any) -> tuple[Any, Any]:
    """``K'`` and ``u_e`` as torch tensors, built once per (params, dtype)."""
    import torch

    return torch.as_tensor(p.K.T.copy(), dtype=dtype), torch.as_tensor(p.u_e, dtype=dtype)


def rk4(s: Any, u: Any, p: QuadrotorParams, h: float, w: Any = None) -> Any:
    """One classical Runge-Kutta step of length ``h`` with ``u`` (and force ``w``) held."""
    k1 = f(s, u, p, w)
    k2 = f(s + 0.5 * h * k1, u, p, w)
    k3 = f(s + 0.5 * h * k2, u, p, w)
    k4 = f(s + h * k3, u, p, w)
    return s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def saturate(u: Any, p: QuadrotorParams) -> Any:
    """The rotor limits ``clip(u, u_min, u_max)`` the plant applies, for any backend.

    In torch it is a straight-through clamp: the forward value is exactly the plant's clip, so
    the losses predict the successor the plant produces, while the gradient passes as if
    unclamped. An exact clamp has zero gradient once a rotor saturates, so a network whose
    output drives a rotor past its limit would get no signal from L2/L3/L4 pulling it back.
    """
    mod = type(u).__module__
    if mod.startswith("torch"):
        return u + (u.clamp(p.u_min, p.u_max) - u).detach()
    if mod.startswith("casadi"):
        import casadi as ca

        return ca.fmin(ca.fmax(u, p.u_min), p.u_max)
    return np.clip(u, p.u_min, p.u_max)


def euler_step(s: Any, u_c: Any, p: QuadrotorParams) -> Any:
    """The paper's one-step Euler prediction ``s + dt_c f(s, sat(u_e + K s + u_c))`` (eq. 4).

    The thrust is saturated to the rotor limits as in the plant (the paper leaves it
    unsaturated, so L2-L4 would predict successors the plant can never produce).
    """
    return s + p.dt_c * f(s, saturate(total_thrust(s, u_c, p), p), p)


@dataclass(frozen=True)
class SimSettings:
    """Closed-loop simulation: ``steps`` control periods, ``substeps`` RK4 steps in each.

    In perturbed (scenario) episodes a drone flipped past 90 degrees of tilt has lost control:
    its rotors are cut and it falls; one more than ``crash_depth`` below the ground has
    crashed: its state is frozen for the rest of the episode. Neither calls its controller
    again (the model knows no ground; an MPC chasing a diverged state would also burn seconds
    per solve).
    """

    steps: int = setting(300, ge=1)
    substeps: int = setting(10, ge=1)
    crash_depth: float = setting(0.5, gt=0)

    def __post_init__(self) -> None:
        validate(self, "sim")


__all__ = [
    "NX",
    "NU",
    "STATE_NAMES",
    "QuadrotorParams",
    "SimSettings",
    "f",
    "total_thrust",
    "saturate",
    "rk4",
    "euler_step",
]
