"""Independent reference implementations the tests check the package against (not part of the
package: nothing in ``pimpcs`` calls them)."""

from __future__ import annotations

import numpy as np
import torch

from pimpcs.learn.losses import row_control, row_dynamics, row_feasibility, row_lyapunov
from pimpcs.systems.base import System, rk4, saturate, total_input


def plant_step_numpy(s: np.ndarray, u_c: np.ndarray, system: System, substeps: int):
    """Numpy reference of :func:`pimpcs.simulation.simulate.plant_step`: ``u = clip(u_e + K s
    + u_c)`` held over one control period, ``substeps`` RK4 steps of the true ODE."""
    u = saturate(total_input(s, u_c, system), system)
    h = system.dt_c / substeps
    for _ in range(substeps):
        s = rk4(s, u, system, h)
    return s, u


def control_loss(u_hat: torch.Tensor, u_c: torch.Tensor) -> torch.Tensor:
    """L1 over a batch: the mean of :func:`~pimpcs.learn.losses.row_control`."""
    return row_control(u_hat, u_c).mean(-1)


def dynamics_loss(
    s_hat_plus: torch.Tensor, s_plus: torch.Tensor, scale: torch.Tensor | None = None
) -> torch.Tensor:
    """L2 over a batch: the mean of :func:`~pimpcs.learn.losses.row_dynamics`."""
    return row_dynamics(s_hat_plus, s_plus, scale).mean(-1)


def lyapunov_loss(s: torch.Tensor, s_hat_plus: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """L3 over a batch: the mean of :func:`~pimpcs.learn.losses.row_lyapunov`."""
    return row_lyapunov(s, s_hat_plus, P).mean(-1)


def feasibility_loss(s_hat_plus: torch.Tensor, system: System) -> torch.Tensor:
    """L4 over a batch: squared hinge of the state constraints ``g(s^+) <= 0``, summed over
    them, the mean of :func:`~pimpcs.learn.losses.row_feasibility`."""
    return row_feasibility(s_hat_plus, system).mean(-1)
