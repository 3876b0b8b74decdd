"""Planar quadrotor of the paper (``dynamics=planar_quadrotor``).

The state is ``s = [x, y, theta, xdot, ydot, thetadot]`` and the rotor thrusts are
``u = [u_R, u_L] = u_e + u_s + u_c``: hover thrust ``u_e``, a fixed linear stabilizer
``u_s = K s`` (zero gains on x and y) and the controller's correction ``u_c``. The state
constraint is ``y >= 0`` (the ground); success is reaching the landing pad
``[-0.5, 0.5] x [0, 0.5]`` and staying there.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any, ClassVar

import numpy as np
import scipy.linalg

from pimpcs.systems.base import System, backend, euler_step, rk4, saturate, total_input
from pimpcs.util.schema import setting, validate

NX = 6
NU = 2
STATE_NAMES = ("x", "y", "theta", "xdot", "ydot", "thetadot")


@dataclass(frozen=True)
class PlanarQuadrotor(System):
    """Physical parameters, the stabilizer's LQR weights and the control period.

    Thrust limits are per rotor and apply to the *total* thrust ``u_e + u_s + u_c``: the
    simulator saturates to them (actuator limits) and the MPC constrains them.
    """

    name: ClassVar[str] = "planar_quadrotor"
    state_names: ClassVar[tuple[str, ...]] = STATE_NAMES
    state_units: ClassVar[tuple[str, ...]] = ("m", "m", "rad", "m/s", "m/s", "rad/s")
    input_names: ClassVar[tuple[str, ...]] = ("u_R", "u_L")
    disturbance_names: ClassVar[tuple[str, ...]] = ("F_x", "F_y")
    mismatch_params: ClassVar[tuple[str, ...]] = ("m", "J", "L")
    velocity_states: ClassVar[tuple[int, ...]] = (3, 4, 5)
    ode: ClassVar[str] = (
        "xdd = (-sin(th)(uR+uL) + F_x)/m; ydd = (cos(th)(uR+uL) + F_y)/m - g; thdd = L(uR-uL)/J"
    )
    default_q: ClassVar[tuple[float, ...]] = (1.0, 1.0, 10.0, 5.0, 5.0, 0.5)
    default_r: ClassVar[tuple[float, ...]] = (5.0, 5.0)
    error_components: ClassVar[tuple[int, ...]] = (0, 1)
    plot_components: ClassVar[tuple[int, int]] = (0, 1)
    plot_series: ClassVar[tuple[int, ...]] = (0, 1, 2)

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

    # ---- the plant ----------------------------------------------------------------------
    def f(self, s: Any, u: Any, w: Any = None, q: Any = None) -> Any:
        """State derivative for total rotor thrusts ``u = [u_R, u_L]`` and an optional external
        force ``w = [F_x, F_y]`` (N). Note: the paper prints ``ydd = (cos(theta)(u_R+u_L) -
        g)/m``, which is dimensionally wrong (it subtracts an acceleration from a force); we
        use the Newton-Euler form ``cos(theta)(u_R+u_L)/m - g``.
        """
        p = self if q is None else q
        sin, cos, c, stack = backend(s)
        th = c(s, 2)
        thrust = c(u, 0) + c(u, 1)
        ax = -sin(th) * thrust / p.m
        ay = cos(th) * thrust / p.m - p.g
        if w is not None:
            ax = ax + c(w, 0) / p.m
            ay = ay + c(w, 1) / p.m
        return stack([c(s, 3), c(s, 4), c(s, 5), ax, ay, p.L * (c(u, 0) - c(u, 1)) / p.J])

    @property
    def u_max(self) -> float:
        return self.u_max_factor * self.m * self.g

    @property
    def u_e(self) -> np.ndarray:
        """Hover thrust ``[mg/2, mg/2]``."""
        return np.full(NU, self.m * self.g / 2.0)

    @property
    def u_lower(self) -> np.ndarray:
        return np.full(NU, self.u_min)

    @property
    def u_upper(self) -> np.ndarray:
        return np.full(NU, self.u_max)

    @property
    def state_lower(self) -> np.ndarray:
        lo = np.full(NX, -np.inf)
        lo[1] = 0.0  # y >= 0: the ground
        return lo

    @property
    def goal_lower(self) -> np.ndarray:
        lo = np.full(NX, -np.inf)
        lo[:2] = (-0.5, 0.0)  # the landing pad [-0.5, 0.5] x [0, 0.5] (paper)
        return lo

    @property
    def goal_upper(self) -> np.ndarray:
        hi = np.full(NX, np.inf)
        hi[:2] = (0.5, 0.5)
        return hi

    @property
    def start_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return (-2.5, 3.5, 0.0, 0.0, 0.0, 0.0), (2.5, 6.5, 0.0, 0.0, 0.0, 0.0)

    @property
    def ood_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return (-4.0, 2.5, -0.3, -1.0, -1.0, -0.5), (4.0, 9.0, 0.3, 1.0, 1.0, 0.5)

    @property
    def test_cases(self) -> tuple[tuple[float, ...], ...]:
        return (2.0, 6.0, 0.0, 0.0, 0.0, 0.0), (0.0, 5.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def aux_halfwidth(self) -> tuple[float, ...]:
        return (0.5, 0.5, 0.1, 0.2, 0.2, 0.2)

    def lost(self, s: np.ndarray) -> np.ndarray:
        """Flipped past 90 degrees of tilt: the rotors are cut and it falls."""
        return np.abs(np.asarray(s)[..., 2]) > np.pi / 2

    # ---- linearisation and stabilizer ---------------------------------------------------
    @cached_property
    def linear(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous-time linearisation ``(A, B)`` at hover, for inputs ``u - u_e`` (closed
        form; the generic CasADi Jacobian agrees to rounding)."""
        A = np.zeros((NX, NX))
        A[0, 3] = A[1, 4] = A[2, 5] = 1.0
        A[3, 2] = -self.g
        B = np.zeros((NX, NU))
        B[4, :] = 1.0 / self.m
        B[5, :] = [self.L / self.J, -self.L / self.J]
        return A, B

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


# The paper's names, kept for the quadrotor's own tests and scripts.
QuadrotorParams = PlanarQuadrotor


def f(s: Any, u: Any, system: PlanarQuadrotor, w: Any = None) -> Any:
    return system.f(s, u, w)


def total_thrust(s: Any, u_c: Any, system: PlanarQuadrotor) -> Any:
    return total_input(s, u_c, system)


__all__ = [
    "NX",
    "NU",
    "STATE_NAMES",
    "PlanarQuadrotor",
    "QuadrotorParams",
    "f",
    "total_thrust",
    "saturate",
    "rk4",
    "euler_step",
]
