"""Safe by construction: a runtime safety filter with MPC fallback, and a statistical certificate.

**Filter** (``safety=filter``). At every step the surrogate proposes ``u_c``; the filter checks it
with the nominal model, batched over all episodes:

1. input limits: the commanded input ``u_e + K y + u_c`` within the system's limits (up to
   ``input_tol`` of each input's range where it is finite: the plant clips, but a command far
   outside is a network that left its data);
2. state constraints over ``horizon`` periods: the nominal plant under the surrogate in closed
   loop stays inside the system's constraint box, tightened by ``state_margin`` (every predicted
   ``g(s) <= -state_margin``);
3. Lyapunov decrease: ``V(s+) <= (1 - margin) V(s)`` for the one-step nominal successor, outside
   the goal set ``V(s) <= goal_v`` (default: the largest ``V`` at the corners of the system's
   goal box at rest, so resting inside the goal needs no decrease).

Where the check fails the MPC acts for that step (warm-started from its own plan of the previous
step when it acted then, cold otherwise, without the slow ipopt retry: a fallback must be
quick). Steps of episodes that already crashed are neither checked nor counted.

**Compiled check.** Where the policy is an MLP (:func:`~pimpcs.deploy.filter_check.network_of`)
the proposal and the whole check (network and nominal plant unrolled over the horizon, the three
tests) are one compiled CasADi function (:mod:`pimpcs.deploy.filter_check`), called once per
step for all episodes; the applied proposal is then that function's float64 forward pass of the
network's weights (the torch model's, up to its dtype's rounding). Any other policy is checked by
:meth:`SafetyFilter.check`, the Python reference the compiled check is tested against.

**Failed fallback solves.** Every fallback solve's status is recorded (``solves``: step, row,
success, return status, wall time). When the MPC's solve fails (``success`` false), the filter
applies, by rule: the *next input of the previous plan* of that episode, where the MPC's last
successful solve for it was at the previous step (the plan's second stage, what it intended for
now); else the *safe default* ``u_c = 0``: the equilibrium input plus the system's fixed
stabilizer, ``u = u_e + K s`` (the equilibrium input where K = 0). Failed solves are counted
(:meth:`SafetyFilter.fallback_failures`) and never become a warm start.

**Certificate.** From ``n`` independent episodes of a scenario with ``k`` successes, the exact
(Clopper-Pearson) one-sided lower bound ``p_lcb`` with ``P(p >= p_lcb) >= 1 - delta``:
``scipy.stats.binomtest(k, n, alternative="greater").proportion_ci(1 - delta, "exact").low``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from pimpcs.deploy.filter_check import CompiledCheck, check_settings, network_of
from pimpcs.expert import NMPC, MPCSettings
from pimpcs.expert.mpc import solver_library
from pimpcs.learn.lyapunov import V
from pimpcs.simulation.scenarios import Realization
from pimpcs.simulation.simulate import Policy, SimSettings, plant_step, simulate
from pimpcs.systems.base import System, total_input, violation
from pimpcs.util.schema import setting, validate


@dataclass(frozen=True)
class SafetySettings:
    """``conf/safety``: ``none`` runs the surrogate alone, ``filter`` wraps it."""

    kind: str = setting("none", choices=("none", "filter"))
    horizon: int = setting(10, ge=1)  # periods forward-simulated with the nominal model
    # tightening of the state constraints checked on the predictions (>= 0: a negative margin
    # would loosen g(s) <= 0)
    state_margin: float = setting(0.0, ge=0)
    margin: float = setting(0.0, ge=0, lt=1)  # required relative decrease of V per step
    goal_v: float | None = setting(None, ge=0)  # V below which no decrease is required
    input_tol: float = setting(0.02, ge=0)  # fraction of an input's range allowed past a limit
    # RK4 steps per period of the check's predictions: 1 is the MPC's own prediction model
    # (10, the simulator's, costs ~10x per step for the same verdict up to O(dt^4))
    substeps: int = setting(1, ge=1)
    timing_episodes: int = setting(3, ge=0)  # single-episode runs per scenario for latency

    def __post_init__(self) -> None:
        validate(self, "safety")

    @property
    def enabled(self) -> bool:
        return self.kind == "filter"


_ROW_TRUE, _ROW_FALSE = np.ones(1, dtype=bool), np.zeros(1, dtype=bool)
_ROW_TRUE.flags.writeable = _ROW_FALSE.flags.writeable = False


class SafetyFilter:
    """Batch policy ``(B, nx) -> (B, nu)``: the surrogate where its action passes the check, the
    MPC where it does not. Row ``i`` of every call is episode ``i``; call :meth:`reset` between
    batches of episodes.

    ``checks`` and ``fallbacks`` record, per call, the check result and where the MPC acted
    (both over the active rows only; inactive rows are ``False`` in both).
    """

    def __init__(
        self,
        policy: Policy,
        system: System,
        mpc: MPCSettings,
        P: np.ndarray,
        st: SafetySettings,
        compiled: bool = True,
        cache_root: str | None = None,
    ) -> None:
        self.policy, self.system, self.P, self.st = policy, system, np.asarray(P), st
        self.substeps = st.substeps
        settings = check_settings(st, self.P, system)
        self.goal_v = settings["goal_v"]
        fb = replace(mpc, fallback=None)
        self.expert = NMPC(system, fb, library=solver_library(system, fb, cache_root))
        net = network_of(policy) if compiled else None
        self.compiled: CompiledCheck | None = None
        if net is not None:
            self.compiled = CompiledCheck(net, system, self.P, **settings)
        self.reset()

    def reset(self) -> None:
        self.step = 0
        self.active: np.ndarray | None = None
        self.checks: list[np.ndarray] = []
        self.fallbacks: list[np.ndarray] = []
        # fallback solves: (step, row, success, return status, wall s)
        self.solves: list[tuple[int, int, bool, str, float]] = []
        self.check_s: list[float] = []  # per call: wall time of the proposal and its check
        self.fallback_s: list[float] = []  # per call: wall time of the fallback solves
        self._warm: dict[int, tuple[int, tuple]] = {}  # row -> (step, MPC warm-start state)

    def set_active(self, active: np.ndarray) -> None:
        """Rows still flying (set by the simulator before each call)."""
        self.active = np.asarray(active, dtype=bool)

    def check(self, y: np.ndarray, u_c: np.ndarray) -> np.ndarray:
        """(B,) True where the proposed corrections ``u_c`` at states ``y`` pass all checks: the
        Python reference (the policy called ``horizon - 1`` times, the plant ``horizon`` times);
        the compiled check (:mod:`~pimpcs.deploy.filter_check`) gives the same verdicts."""
        system, st = self.system, self.st
        u = total_input(y, u_c, system)
        span = system.u_upper - system.u_lower
        tol = np.where(np.isfinite(span), st.input_tol * np.nan_to_num(span, posinf=0.0), 0.0)
        ok = ((u >= system.u_lower - tol) & (u <= system.u_upper + tol)).all(1)
        s1, _ = plant_step(y, u_c, system, self.substeps)
        v0, v1 = V(y, self.P), V(s1, self.P)
        ok &= (v1 <= (1.0 - st.margin) * v0) | (v0 <= self.goal_v)
        s = s1
        for k in range(st.horizon):
            ok &= violation(s, system) <= -st.state_margin
            if k + 1 < st.horizon:
                uc = np.asarray(self.policy(s)).reshape(-1, system.nu)
                s, _ = plant_step(s, uc, system, self.substeps)
        return ok

    def _fallback(self, i: int, y: np.ndarray) -> np.ndarray:
        """The MPC's correction for row ``i``; on a failed solve the stated rule (module doc)."""
        ex = self.expert
        prev = self._warm.get(i)
        recent = prev is not None and prev[0] == self.step - 1
        if recent:
            ex.set_warm_state(prev[1])
        else:
            ex.reset()
        u, stats = ex.solve(y)
        self.solves.append((self.step, i, bool(stats.success), stats.status, stats.wall_s))
        if stats.success:
            self._warm[i] = (self.step, ex.warm_state())
            return u
        self._warm.pop(i, None)
        if recent and prev[1][0] is not None:  # the previous plan's correction for this step
            return ex.planned_correction(prev[1][0], 1)
        return np.zeros(self.system.nu)  # safe default: u = u_e + K s

    def __call__(self, y: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        c = self.compiled
        if c is not None and c.kernel is not None and np.ndim(y) == 2 and len(y) == 1:
            return self._one(t0, y)
        y = np.atleast_2d(np.asarray(y, dtype=float))
        B, nu = len(y), self.system.nu
        act = np.ones(B, dtype=bool) if self.active is None else self.active
        if c is not None:
            u, ok, _ = c(y)
            ok &= act
        else:
            ok = np.zeros(B, dtype=bool)
            u = np.asarray(self.policy(y), dtype=float).reshape(B, nu).copy()
            if act.any():
                ok[act] = self.check(y[act], u[act])
        t1 = time.perf_counter()
        fb = act & ~ok
        if fb.any():
            for i in np.flatnonzero(fb):
                u[i] = self._fallback(int(i), y[i])
        self._record(t0, t1, ok, fb)
        return u

    def _one(self, t0: float, y: np.ndarray) -> np.ndarray:
        """:meth:`__call__` for one episode with the generated check, as deployed: one C call
        and a few scalar operations (the records are shared read-only one-row arrays)."""
        nu = self.system.nu
        o = self.compiled.kernel(y[0])  # [*u_c, input_ok, decrease_ok, state_ok], its buffer
        flying = self.active is None or bool(self.active[0])
        ok = flying and o[nu] > 0.5 and o[nu + 1] > 0.5 and o[nu + 2] > 0.5
        u = o[None, :nu].copy()
        t1 = time.perf_counter()
        fb = flying and not ok
        if fb:
            u[0] = self._fallback(0, np.asarray(y[0], dtype=float))
        self._record(t0, t1, _ROW_TRUE if ok else _ROW_FALSE, _ROW_TRUE if fb else _ROW_FALSE)
        return u

    def _record(self, t0: float, t1: float, ok: np.ndarray, fb: np.ndarray) -> None:
        """One step's records: the check's time (``t0`` to ``t1``), the fallback's (to now),
        which rows passed and which fell back."""
        self.check_s.append(t1 - t0)
        self.fallback_s.append(time.perf_counter() - t1)
        self.checks.append(ok)
        self.fallbacks.append(fb)
        self.step += 1
        self.active = None

    def fallback_failures(self, rows: slice = slice(None)) -> int:
        """Failed fallback solves (of episodes ``rows``) since :meth:`reset`."""
        idx = np.arange(len(self.fallbacks[0]) if self.fallbacks else 0)[rows]
        keep = set(idx.tolist())
        return sum(1 for _, i, ok, _, _ in self.solves if not ok and i in keep)

    def fallback_rate(self, rows: slice = slice(None)) -> float:
        """Fraction of the active steps (of episodes ``rows``) at which the MPC acted."""
        fb, chk = np.array(self.fallbacks)[:, rows], np.array(self.checks)[:, rows]
        n = int((fb | chk).sum())
        return float(fb.sum() / n) if n else 0.0


def filter_latency(
    filt: SafetyFilter, s0: np.ndarray, real: Realization, sim: SimSettings
) -> dict[str, float]:
    """Per-step wall time of the filtered controller on single episodes (B = 1, as deployed)
    over every step of ``len(s0)`` episodes: the whole step (``filter_step_ms_*``), the
    proposal and its check alone (``filter_check_us_*``), the steps that did not fall back
    (``filter_pass_us_*``) and the fallback's MPC solves where it acted
    (``fallback_ms_mean``, NaN where it never did)."""
    lat: list[float] = []
    chk: list[float] = []
    fbt: list[float] = []
    fell: list[bool] = []

    class Timed:
        def set_active(self, a: np.ndarray) -> None:
            filt.set_active(a)

        def __call__(self, y: np.ndarray) -> np.ndarray:
            t0 = time.perf_counter()
            out = filt(y)
            lat.append(time.perf_counter() - t0)
            chk.append(filt.check_s[-1])
            fbt.append(filt.fallback_s[-1])
            fell.append(bool(filt.fallbacks[-1].any()))
            return out

    for i in range(len(s0)):
        filt.reset()
        simulate(Timed(), s0[i : i + 1], filt.system, sim, real.take([i]))
    a, c, f = np.array(lat) * 1e3, np.array(chk) * 1e6, np.array(fbt) * 1e3
    fb = np.array(fell, dtype=bool)
    return {
        "filter_step_ms_mean": float(a.mean()),
        "filter_step_ms_p99": float(np.percentile(a, 99)),
        "filter_check_us_mean": float(c.mean()),
        "filter_check_us_median": float(np.median(c)),
        "filter_check_us_p99": float(np.percentile(c, 99)),
        "filter_pass_us_mean": float(a[~fb].mean() * 1e3) if (~fb).any() else math.nan,
        "filter_pass_us_median": float(np.median(a[~fb]) * 1e3) if (~fb).any() else math.nan,
        "fallback_ms_mean": float(f[fb].mean()) if fb.any() else math.nan,
    }


def lower_bound(k: int, n: int, delta: float) -> float:
    """Exact one-sided Clopper-Pearson bound, ``P(p >= bound) >= 1 - delta``, from k of n."""
    if n <= 0:
        return 0.0
    # scipy.stats is imported where used: a run's config check (which loads this module) refuses
    # a bad input without it (docs/development.md, Imports)
    from scipy.stats import binomtest

    return float(
        binomtest(int(k), int(n), alternative="greater").proportion_ci(1 - delta, "exact").low
    )


def episodes_needed(target: float, delta: float, rate: float = 1.0, n_max: int = 10**6) -> int:
    """Fewest episodes whose bound reaches ``target`` if a fraction ``rate`` of them succeed
    (with ``rate = 1``: ``n >= ln(delta) / ln(target)``); ``-1`` if ``rate`` is too low."""
    if rate <= target:
        return -1
    if rate >= 1.0:
        return max(1, math.ceil(math.log(delta) / math.log(target)))
    lo, hi = 1, n_max
    if lower_bound(math.floor(rate * hi), hi, delta) < target:
        return -1
    while lo < hi:  # the bound grows with n at a fixed rate (up to rounding of k)
        mid = (lo + hi) // 2
        if lower_bound(math.floor(rate * mid), mid, delta) >= target:
            hi = mid
        else:
            lo = mid + 1
    return lo


def certificate(successes: np.ndarray, safes: np.ndarray, delta: float) -> dict[str, float]:
    """``success_lcb``, ``safe_lcb`` and ``n_episodes`` from per-episode outcomes."""
    n = len(successes)
    return {
        "success_lcb": lower_bound(int(np.sum(successes)), n, delta),
        "safe_lcb": lower_bound(int(np.sum(safes)), n, delta),
        "n_episodes": float(n),
    }
