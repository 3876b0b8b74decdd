"""Closed-loop simulator: zero-order hold at ``dt_c``, RK4 substeps of the true ODE.

A *policy* maps a batch of states ``(B, nx)`` to corrections ``u_c`` ``(B, nu)``. Batch policies
(the surrogate) simulate all initial states at once; stateful single-trajectory policies (the
MPC) are called with ``B = 1``. The plant is any :class:`~pimpcs.systems.base.System`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from pimpcs.simulation.scenarios import Realization
from pimpcs.systems.base import System, rk4, saturate, total_input, violation
from pimpcs.util.ccompile import compile_c, process_dir
from pimpcs.util.schema import setting, validate

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimSettings:
    """Closed-loop simulation: ``steps`` control periods, ``substeps`` RK4 steps in each.

    In perturbed (scenario) episodes a plant that lost control for good (the system's
    :meth:`~pimpcs.systems.base.System.lost`, e.g. flipped past 90 degrees) gets zero
    input and evolves on; one that left its constraint box by more than ``crash_depth`` has
    crashed: its state is frozen for the rest of the episode. Neither calls its controller
    again (the model knows no ground; an MPC chasing a diverged state would also burn seconds
    per solve).
    """

    steps: int = setting(300, ge=1)
    substeps: int = setting(10, ge=1)
    crash_depth: float = setting(0.5, gt=0)

    def __post_init__(self) -> None:
        validate(self, "sim")


Policy = Callable[[np.ndarray], np.ndarray]


@dataclass
class Rollout:
    """``states`` (B, T+1, nx), ``u_c`` (B, T, nu) and applied inputs ``u`` (B, T, nu)."""

    states: np.ndarray
    u_c: np.ndarray
    u: np.ndarray
    dt: float

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.states.shape[1]) * self.dt


@lru_cache(maxsize=32)
def _plant(system: System, substeps: int) -> ca.Function:
    """One control period of the nominal plant, compiled by CasADi from the system's ``f``.

    Same expression as the numpy path, evaluated as one call instead of ~40 small numpy ops
    per step (the per-step overhead dominated single-trajectory expert rollouts).
    """
    s, uc = ca.SX.sym("s", system.nx), ca.SX.sym("uc", system.nu)
    u = saturate(total_input(s, uc, system), system)
    x, h = s, system.dt_c / substeps
    for _ in range(substeps):
        x = rk4(x, u, system, h)
    return ca.Function("plant", [s, uc], [x, u])


@lru_cache(maxsize=32)
def _perturbed_plant(system: System, substeps: int) -> ca.Function:
    """One period of a perturbed plant: the applied input ``u`` and ``theta`` (the scales of
    the system's ``mismatch_params``, then the external force) as inputs, so one compiled
    function serves every episode of every scenario."""
    k = len(system.mismatch_params)
    s, u = ca.SX.sym("s", system.nx), ca.SX.sym("u", system.nu)
    th = ca.SX.sym("theta", k + system.nw)
    q = system.scaled(th[:k])
    w = th[k:] if system.nw else None
    x, h = s, system.dt_c / substeps
    for _ in range(substeps):
        x = rk4(x, u, system, h, w, q)
    return ca.Function("plant_perturbed", [s, u, th], [x])


# Batches at least this large evaluate the plant as compiled C (below); smaller ones (single
# expert trajectories, test cases, the tests' tiny suites) do not repay the compile.
COMPILE_MIN_BATCH = 64
_NO_CC: list[str] = []  # why compiling failed, once: then the virtual machine for good


@lru_cache(maxsize=32)
def _batched(kind: str, system: System, substeps: int, B: int) -> ca.Function:
    """The plant (``kind``: nominal / perturbed) over ``B`` columns: CasADi's ``map``, for
    ``B >= COMPILE_MIN_BATCH`` generated as C and built by the system compiler (~0.4 s once
    per process and size; then about 2x faster than CasADi's virtual machine, the same
    operations in the same order, ``-ffp-contract=off``: the same bits). Without a compiler,
    or if the build fails, the map runs in CasADi's virtual machine (logged once)."""
    F = (_plant if kind == "nominal" else _perturbed_plant)(system, substeps)
    Fm = F.map(B) if B > 1 else F
    if B < COMPILE_MIN_BATCH or _NO_CC:
        return Fm
    try:
        d = process_dir("pimpcs-plant-")  # removed at exit
        name = f"{Fm.name()}_{kind}_{substeps}_{B}_{abs(hash(system))}"
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(Fm)
        cg.generate(f"{d}/")
        so = compile_c(d / f"{name}.c", d / f"{name}.so", ["-ffp-contract=off"])
        return ca.external(Fm.name(), str(so))
    except (RuntimeError, OSError) as e:
        _NO_CC.append(str(e))
        log.warning("simulator: no compiled plant (%s); CasADi's virtual machine instead", e)
        return Fm


def plant_step(s: np.ndarray, u_c: np.ndarray, system: System, substeps: int) -> tuple:
    """Apply ``u = clip(u_e + K s + u_c)`` for one control period; return ``(s_next, u)``.

    ``s`` (B, nx), ``u_c`` (B, nu); the RK4 substeps integrate the true ODE with ``u`` held.
    """
    F = _batched("nominal", system, substeps, s.shape[0])
    x, u = F(s.T, u_c.T)
    return np.asarray(x).T.reshape(s.shape), np.asarray(u).T.reshape(u_c.shape)


def simulate(
    policy: Policy,
    s0: np.ndarray,
    system: System,
    sim: SimSettings,
    real: Realization | None = None,
) -> Rollout:
    """Run ``policy`` in closed loop from each row of ``s0`` for ``sim.steps`` periods.

    With a :class:`~pimpcs.simulation.scenarios.Realization` the plant is perturbed per
    episode (see :func:`simulate_perturbed`); without, it is the nominal plant.
    """
    s0 = np.atleast_2d(np.asarray(s0, dtype=float))
    if s0.shape[1] != system.nx:
        raise ValueError(f"initial states must have shape (B, {system.nx}), got {s0.shape}")
    if real is not None:
        return simulate_perturbed(policy, s0, system, sim, real)
    B, T = s0.shape[0], sim.steps
    states = np.empty((B, T + 1, system.nx))
    u_c = np.empty((B, T, system.nu))
    u = np.empty((B, T, system.nu))
    states[:, 0] = s0
    s = s0
    for k in range(T):
        uc = np.asarray(policy(s), dtype=float).reshape(B, system.nu)
        s, uk = plant_step(s, uc, system, sim.substeps)
        u_c[:, k], u[:, k], states[:, k + 1] = uc, uk, s
    return Rollout(states=states, u_c=u_c, u=u, dt=system.dt_c)


def simulate_perturbed(
    policy: Policy, s0: np.ndarray, system: System, sim: SimSettings, real: Realization
) -> Rollout:
    """Closed loop with the perturbations of ``real``, which the controller never sees.

    Per period ``k``: the controller measures ``y_k = s_{k-d} + noise_k`` (delay ``d``), the
    whole control law acts on it, ``u_cmd = sat(u_e + K y_k + u_c(y_k))``; the actuators pass
    it through a first-order lag and the per-input efficiencies; the plant with its own
    (scaled) parameters integrates that input under the external force. ``Rollout.u`` is the
    input the actuators produced.
    """
    B, T = s0.shape[0], sim.steps
    if len(real) != B or real.steps < T:
        raise ValueError(f"realization covers {len(real)} x {real.steps}, need {B} x {T}")
    F = _batched("perturbed", system, sim.substeps, B)
    states = np.empty((B, T + 1, system.nx))
    u_c = np.empty((B, T, system.nu))
    u = np.empty((B, T, system.nu))
    states[:, 0] = s0
    rows = np.arange(B)
    lag = real.lag[:, None]
    u_act = np.tile(system.u_e, (B, 1))  # the actuators start at the equilibrium input
    crashed = np.zeros(B, dtype=bool)  # far outside the constraint box: frozen
    lost = np.zeros(B, dtype=bool)  # control lost for good: zero input
    for k in range(T):
        y = states[rows, np.maximum(k - real.delay, 0)] + real.noise[:, k]
        done = crashed | lost
        uc = np.zeros((B, system.nu))
        if not done.all():
            if hasattr(policy, "set_active"):  # e.g. the safety filter: skip finished rows
                policy.set_active(~done)
            uc = np.asarray(policy(y), dtype=float).reshape(B, system.nu)
            uc[done] = 0.0
        u_cmd = saturate(total_input(y, uc, system), system)
        u_act = lag * u_act + (1.0 - lag) * u_cmd
        uk = real.eff * u_act
        uk[done] = 0.0
        theta = np.hstack([real.scale, real.wind[:, k]])
        x = np.asarray(F(states[:, k].T, uk.T, theta.T)).T.reshape(B, system.nx)
        x[crashed] = states[crashed, k]
        states[:, k + 1] = x
        u_c[:, k], u[:, k] = uc, uk
        crashed |= violation(x, system) > sim.crash_depth
        lost |= system.lost(x)
    return Rollout(states=states, u_c=u_c, u=u, dt=system.dt_c)


def zero_policy(nu: int) -> Policy:
    """``u_c = 0``: the stabilizer alone (the control law without a correction)."""

    def policy(s: np.ndarray) -> np.ndarray:
        return np.zeros((np.shape(s)[0], nu))

    return policy
