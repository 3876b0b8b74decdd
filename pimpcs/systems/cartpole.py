"""Cart-pole on a track (``dynamics=cartpole``): balance the pole upright over the centre.

The state is ``s = [x, theta, xdot, thetadot]`` (cart position on the track, pole angle from
upright, positive leaning towards +x) and the input is the horizontal force ``F`` on the cart.
There is no fixed stabilizer (``K = 0``: the network commands the whole force) and the
equilibrium force is 0. The state constraint is the track ``|x| <= x_max``; success is the pole
within ``goal_theta`` of upright with the cart within ``goal_x`` of the centre, kept to the end
of the episode. Starts are tilted (up to 0.2 rad) anywhere on 70% of the track, so a start
near an end, leaning outwards, needs the track constraint: a controller that ignores it
(the LQR baseline) runs into the end stop.

Equations of a uniform pole of mass ``m`` and half-length ``l`` on a cart of mass ``M``
(frictionless; Barto, Sutton and Anderson 1983, corrected by Florian 2007), with an external
horizontal force ``w`` on the cart:

    thdd = (g sin th - cos th (F + w + m l thd^2 sin th) / (M + m))
           / (l (4/3 - m cos^2 th / (M + m)))
    xdd  = (F + w + m l (thd^2 sin th - thdd cos th)) / (M + m)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from pimpcs.systems.base import System, backend
from pimpcs.util.schema import setting, validate


@dataclass(frozen=True)
class CartPole(System):
    """Masses, pole half-length, force limit, track and goal sizes, control period."""

    name: ClassVar[str] = "cartpole"
    state_names: ClassVar[tuple[str, ...]] = ("x", "theta", "xdot", "thetadot")
    state_units: ClassVar[tuple[str, ...]] = ("m", "rad", "m/s", "rad/s")
    input_names: ClassVar[tuple[str, ...]] = ("F",)
    disturbance_names: ClassVar[tuple[str, ...]] = ("F_w",)
    mismatch_params: ClassVar[tuple[str, ...]] = ("M", "m", "l")
    velocity_states: ClassVar[tuple[int, ...]] = (2, 3)
    ode: ClassVar[str] = (
        "thdd = (g sin th - cos th (F + F_w + m l thd^2 sin th)/(M + m)) / "
        "(l (4/3 - m cos^2 th/(M + m))); xdd = (F + F_w + m l (thd^2 sin th - thdd cos th))/(M + m)"
    )
    default_q: ClassVar[tuple[float, ...]] = (2.0, 10.0, 0.5, 0.5)
    default_r: ClassVar[tuple[float, ...]] = (0.05,)
    error_components: ClassVar[tuple[int, ...]] = (0, 1)
    plot_components: ClassVar[tuple[int, int]] = (0, 1)
    plot_series: ClassVar[tuple[int, ...]] = (0, 1, 2)

    M: float = setting(1.0, gt=0)  # kg, cart
    m: float = setting(0.1, gt=0)  # kg, pole
    l: float = setting(0.5, gt=0)  # noqa: E741 - m, half-length of the pole
    g: float = setting(9.81, gt=0)  # m/s^2
    dt_c: float = setting(0.05, gt=0)  # s, zero-order-hold control period (20 Hz)
    f_max: float = setting(10.0, gt=0)  # N, |F| <= f_max
    x_max: float = setting(1.0, gt=0)  # m, the track: |x| <= x_max
    goal_x: float = setting(0.1, gt=0)  # m, success: |x| <= goal_x ...
    goal_theta: float = setting(0.05, gt=0)  # rad, ... and |theta| <= goal_theta

    def __post_init__(self) -> None:
        validate(self, "dynamics")
        if self.goal_x >= self.x_max:
            raise ValueError(
                f"dynamics.goal_x={self.goal_x} must be below dynamics.x_max={self.x_max}"
            )

    def f(self, s: Any, u: Any, w: Any = None, q: Any = None) -> Any:
        p = self if q is None else q
        sin, cos, c, stack = backend(s)
        th, thd = c(s, 1), c(s, 3)
        F = c(u, 0) if w is None else c(u, 0) + c(w, 0)
        mt = p.M + p.m
        st, ct = sin(th), cos(th)
        tmp = (F + p.m * p.l * thd * thd * st) / mt
        thdd = (p.g * st - ct * tmp) / (p.l * (4.0 / 3.0 - p.m * ct * ct / mt))
        xdd = tmp - p.m * p.l * thdd * ct / mt
        return stack([c(s, 2), thd, xdd, thdd])

    @property
    def u_e(self) -> np.ndarray:
        return np.zeros(1)

    @property
    def u_lower(self) -> np.ndarray:
        return np.array([-self.f_max])

    @property
    def u_upper(self) -> np.ndarray:
        return np.array([self.f_max])

    @property
    def state_lower(self) -> np.ndarray:
        return np.array([-self.x_max, -np.inf, -np.inf, -np.inf])

    @property
    def state_upper(self) -> np.ndarray:
        return np.array([self.x_max, np.inf, np.inf, np.inf])

    @property
    def goal_lower(self) -> np.ndarray:
        return np.array([-self.goal_x, -self.goal_theta, -np.inf, -np.inf])

    @property
    def goal_upper(self) -> np.ndarray:
        return np.array([self.goal_x, self.goal_theta, np.inf, np.inf])

    @property
    def start_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        # 0.7 x_max leaning 0.2 rad outwards is about the worst start the MPC still catches
        # inside its tightened track (0.95 m) with 10 N: there the track constraint binds
        a = 0.7 * self.x_max
        return (-a, -0.2, 0.0, 0.0), (a, 0.2, 0.0, 0.0)

    @property
    def ood_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        a = 0.7 * self.x_max
        return (-a, -0.25, -0.3, -0.3), (a, 0.25, 0.3, 0.3)

    @property
    def test_cases(self) -> tuple[tuple[float, ...], ...]:
        # leaning outwards near the end of the track (the constraint binds), and centred
        return (0.7 * self.x_max, 0.2, 0.0, 0.0), (0.0, -0.15, 0.0, 0.0)

    @property
    def aux_halfwidth(self) -> tuple[float, ...]:
        return (0.2, 0.1, 0.2, 0.2)

    def lost(self, s: np.ndarray) -> np.ndarray:
        """The pole fell past horizontal: no force can bring it back within the track."""
        return np.abs(np.asarray(s)[..., 1]) > np.pi / 2
