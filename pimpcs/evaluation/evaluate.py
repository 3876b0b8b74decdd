"""Closed-loop evaluation of a surrogate against the MPC (paper's Table I metrics and more).

The surrogate replaces the MPC in the same simulator, all initial states at once. MPC reference
rollouts come from the artifact cache (keyed by dynamics, expert, simulation and initial
states), so sweeps compute them once.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pimpcs.deploy.latency import runtime_latencies
from pimpcs.evaluation.benchmark import (
    baselines,
    benchmark_filtered,
    benchmark_policy,
    episode_outcomes,
    mpc_rollouts,
)
from pimpcs.evaluation.safety import SafetyFilter, SafetySettings
from pimpcs.expert import NMPC, MPCSettings
from pimpcs.expert.data import ExpertRollouts, expert_rollouts
from pimpcs.expert.estimation import ObservedPolicy
from pimpcs.expert.mpc import solver_library
from pimpcs.learn.lyapunov import V
from pimpcs.simulation.metrics import NOMINAL_HEADLINE, expert_split, split_means
from pimpcs.simulation.scenarios import Case, Scenario, SplitSettings, draw_splits
from pimpcs.simulation.simulate import Rollout, SimSettings, simulate
from pimpcs.systems.base import System
from pimpcs.util.cache import ArtifactCache
from pimpcs.util.schema import setting, validate


@dataclass(frozen=True)
class EvalSettings:
    """The scenario suite, its two splits, the plotted test cases and the timing runs.

    ``val`` episodes serve early stopping and the tuning objective; ``test`` episodes every
    reported number. Both are drawn from the same scenarios with different seeds.
    """

    scenarios: tuple[Scenario, ...] = (Scenario(),)
    val: SplitSettings = field(default_factory=lambda: SplitSettings(50, 1, "eval.val"))
    test: SplitSettings = field(default_factory=lambda: SplitSettings(100, 2, "eval.test"))
    # the plotted starts (nominal plant); null: the system's test_cases
    test_cases: tuple[tuple[float, ...], ...] | None = None
    timing_runs: int = setting(3, ge=0)
    # latency of every deployable runtime beside the MPC (~3 s per run: exports, gcc, timing)
    runtime_latency: bool = True
    plots: bool = True  # the case plots and the loss terms' diagnostics.png
    delta: float = setting(0.05, gt=0, lt=1)  # cert.delta: bounds hold at confidence 1 - delta
    cert_target: float = setting(0.95, gt=0, lt=1)  # cert.target: bound to size the test for

    def __post_init__(self) -> None:
        validate(self, "eval")
        if not self.scenarios:
            raise ValueError("the scenario list is empty: select at least one, e.g. [nominal]")
        names = [sc.name for sc in self.scenarios]
        if len(set(names)) != len(names):
            raise ValueError(f"scenario names must be unique, got {names}")
        if self.val.seed == self.test.seed:
            raise ValueError(
                f"eval.val.seed and eval.test.seed are both {self.val.seed}: the splits must differ"
            )

    def for_system(self, system: System) -> EvalSettings:
        """Null test cases set to the system's; their sizes checked."""
        tc = self.test_cases if self.test_cases is not None else system.test_cases
        if any(len(c) != system.nx for c in tc):
            raise ValueError(
                f"eval.test_cases={[list(c) for c in tc]} must be {system.nx}-component states "
                f"of {system.name}: {list(system.state_names)}"
            )
        return replace(self, test_cases=tuple(tuple(map(float, c)) for c in tc))

    @property
    def per_seed(self) -> bool:
        """Whether a split draws each training seed's own episodes (``eval.<split>.per_seed``)."""
        return self.val.per_seed or self.test.per_seed

    def draw(
        self,
        system: System,
        sim: SimSettings,
        hull_points: np.ndarray,
        train_seed: int | None = None,
    ) -> dict[str, list[Case]]:
        """Both splits of every scenario (the OOD test against the hull of ``hull_points``; a
        ``per_seed`` split: ``train_seed``'s own episodes, disjointness checked as ever).

        Drawn once per process for the same settings and points (the seeds of an ensemble job
        and the jobs of a worker evaluate on the same episodes, unless per seed); the arrays
        are read-only.
        """
        hull = np.ascontiguousarray(hull_points, dtype=float)
        seed = train_seed if self.per_seed else None
        key = (repr(self), system, sim.steps, hashlib.sha256(hull).hexdigest(), seed)
        if key not in _DRAWS:
            splits = {"val": self.val, "test": self.test}
            out = draw_splits(self.scenarios, splits, sim.steps, system, hull, seed)
            for case in (c for cs in out.values() for c in cs):
                for a in (case.s0, *vars(case.real).values()):
                    a.setflags(write=False)
            if len(_DRAWS) >= 4:
                _DRAWS.pop(next(iter(_DRAWS)))
            _DRAWS[key] = out
        return {k: list(v) for k, v in _DRAWS[key].items()}


_DRAWS: dict[tuple, dict[str, list[Case]]] = {}


class SurrogatePolicy:
    """Batch policy ``(B, nx) -> (B, nu)`` from a torch model (inference mode, model dtype)."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.model = model.eval()
        self.dtype = next(model.parameters()).dtype

    def __call__(self, s: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.model(torch.as_tensor(s, dtype=self.dtype)).double().numpy()


@dataclass
class EvalResult:
    metrics: dict[str, float]
    cases: list[tuple[Rollout, ExpertRollouts]]  # surrogate and MPC rollouts per test case
    benchmark: dict  # the benchmark JSON of the test split: scenarios and baselines
    # per-episode success / safe on the test split (benchmark.episode_outcomes): outcomes.json
    outcomes: dict = field(default_factory=dict)
    # the episodes' start states per split ({"test": (n, nx), "val": ...}): the datasets the
    # evaluation metrics were computed on (MLflow links them to the metrics)
    starts: dict = field(default_factory=dict)
    # the test split's closed-loop states per scenario, (episodes, steps + 1, nx): where the
    # proved region of attraction is measured against the landings (verify/<scenario>/...)
    visited: dict = field(default_factory=dict)


def lyapunov_decrease_rate(states: np.ndarray, P: np.ndarray) -> float:
    """Fraction of closed-loop steps with ``V(s_{k+1}) < V(s_k)``."""
    v = V(states, P)
    return float(np.mean(v[:, 1:] < v[:, :-1]))


def time_controllers(
    make_policy: Callable[[], Any],
    system: System,
    sim: SimSettings,
    mpc: MPCSettings,
    s0s: np.ndarray,
    runs: int,
    cache_root: str | None = None,
) -> dict[str, float]:
    """Per-step latency and CPU time of whole 15 s closed-loop runs, surrogate vs MPC.

    Both run the same simulator from the same single initial state, one after the other, so
    the ratio is meaningful on a noisy machine even where absolute numbers are not.
    ``make_policy()`` gives the surrogate's policy for each run (a fresh one where it keeps
    per-episode state, e.g. behind an observer).
    """
    expert = NMPC(system, mpc, library=solver_library(system, mpc, cache_root))
    lat: dict[str, list[float]] = {"surrogate": [], "mpc": []}
    cpu: dict[str, list[float]] = {"surrogate": [], "mpc": []}

    def timed(name: str, fn):
        def call(s: np.ndarray) -> np.ndarray:
            t0 = time.perf_counter()
            out = fn(s)
            lat[name].append(time.perf_counter() - t0)
            return out

        return call

    for i in range(runs):
        s0 = s0s[i % len(s0s)][None, :]
        for name, fn in (("surrogate", make_policy()), ("mpc", expert)):
            if name == "mpc":
                expert.reset()
            c0 = time.process_time()
            simulate(timed(name, fn), s0, system, sim)
            cpu[name].append(time.process_time() - c0)
    if not runs:
        return {}
    out = {
        "surrogate_step_ms": 1e3 * float(np.median(lat["surrogate"])),
        "mpc_step_ms": 1e3 * float(np.median(lat["mpc"])),
        "surrogate_run_cpu_s": float(np.mean(cpu["surrogate"])),
        "mpc_run_cpu_s": float(np.mean(cpu["mpc"])),
    }
    out["cpu_time_ratio"] = out["surrogate_run_cpu_s"] / out["mpc_run_cpu_s"]
    return out


def runtime_metrics(model: torch.nn.Module, states: np.ndarray, mpc_step_ms: float) -> dict:
    """``latency/<runtime>_us`` (median per single-state call) of every deployable runtime and
    ``latency/<runtime>_vs_mpc``, how many times faster than the MPC's median step measured in
    the same process (:func:`pimpcs.deploy.latency.runtime_latencies`)."""
    out = {}
    for name, us in runtime_latencies(model, states, n_calls=500).items():
        out[f"latency/{name}_us"] = us
        out[f"latency/{name}_vs_mpc"] = mpc_step_ms * 1e3 / us
    return out


def mpc_references(
    system: System,
    sim: SimSettings,
    mpc: MPCSettings,
    eval_settings: EvalSettings,
    cache: ArtifactCache,
    cases: list[Case],
    n_jobs: int = 2,
    P: np.ndarray | None = None,
) -> tuple[dict[str, ExpertRollouts], ExpertRollouts | None, dict]:
    """What an evaluation compares against, from the cache (computed on a miss).

    Returns ``({scenario: MPC rollouts on the test-split cases}, test-case rollouts,
    baselines)``. The one place that decides which references an evaluation needs, so a sweep
    can compute them before its jobs start.
    """
    refs = {c.name: mpc_rollouts(cache, system, mpc, sim, c, n_jobs) for c in cases}
    base = baselines(cache, system, mpc, sim, cases, P, n_jobs, eval_settings.delta)
    tc = None
    if eval_settings.test_cases:
        tc, _, _ = expert_rollouts(
            cache, system, mpc, sim, np.array(eval_settings.test_cases), 1, desc="MPC test cases"
        )
    return refs, tc, base


def _mean(per: dict[str, dict[str, float]], metric: str) -> float:
    return float(np.mean([m[metric] for m in per.values()]))


def _plant_P(
    P: np.ndarray | None, system: System, learner: System | None, safety: SafetySettings | None
) -> np.ndarray | None:
    """``P`` on the plant's states: an augmented learner's ``P`` is its block on them (``d =
    0``); the safety filter is refused for that learner (its surrogate is not evaluated)."""
    if learner is None:
        return P
    if safety is not None and safety.enabled:
        raise ValueError(
            "safety=filter with learner.inputs=disturbance: the filtered surrogate that "
            "carries the disturbance estimate is not evaluated here; use safety=none"
        )
    return None if P is None else np.asarray(P)[: system.nx, : system.nx]


def _unfiltered_metrics(
    unfiltered: dict[str, dict[str, float]], filtered: dict[str, dict[str, float]]
) -> dict[str, float]:
    """The network alone beside the filtered controller (``unfiltered/<scenario>/<metric>``)
    and how often the filter fell back (``filter/fallback_rate``)."""
    out: dict[str, float] = {}
    for name, m in unfiltered.items():
        out |= {f"unfiltered/{name}/{k}": v for k, v in m.items()}
    out["filter/fallback_rate"] = _mean(filtered, "fallback_rate")
    return out


def _split_metrics(
    test: dict[str, dict[str, float]], val: dict[str, dict[str, float]]
) -> dict[str, float]:
    """``<scenario>/<metric>`` (test split), ``val/<scenario>/<metric>``, the suite's means of
    both splits and the nominal scenario's headline figures."""
    out: dict[str, float] = {}
    for name, m in test.items():
        out |= {f"{name}/{k}": v for k, v in m.items()}
    for name, m in val.items():
        out |= {f"val/{name}/{k}": v for k, v in m.items()}
    for k in ("success_rate", "safe_rate"):
        out[f"suite_{k}"] = _mean(test, k)
        out[f"val/{k}"] = _mean(val, k)
    if "nominal" in test:  # the paper's evaluation: the headline figures
        out |= {k: test["nominal"][k] for k in NOMINAL_HEADLINE}
    return out


def _expert_metrics(
    test: dict[str, dict[str, float]], base: dict
) -> tuple[dict[str, float], dict[str, float], dict[str, list[str]]]:
    """The MPC beside the surrogate (``mpc/<scenario>/<metric>``: its headline on nominal and
    ood, its rates on every scenario's same test episodes) and the suite split by what it
    solves; returns ``(metrics, the MPC's success rate per scenario, the split)``."""
    out: dict[str, float] = {}
    for name in ("nominal", "ood"):
        if name in test:
            out |= {f"mpc/{name}/{k}": base["mpc"][name][k] for k in NOMINAL_HEADLINE[:3]}
    mpc_success = {name: base["mpc"][name]["success_rate"] for name in test if name in base["mpc"]}
    for name in mpc_success:
        out |= {f"mpc/{name}/{k}": base["mpc"][name][k] for k in ("success_rate", "safe_rate")}
    split = expert_split(mpc_success)
    out |= split_means(test, split)
    return out, mpc_success, split


def _lyapunov_metrics(
    P: np.ndarray | None, test: dict, cases: list[Case], rolls: list[Rollout], refs: dict
) -> dict[str, float]:
    """The fraction of decreasing steps of ``V`` on the nominal scenario, the surrogate's
    (``lyapunov/decrease_rate``) and the MPC's (none without ``P`` or a nominal scenario)."""
    if P is None or "nominal" not in test:
        return {}
    i = [c.name for c in cases].index("nominal")
    return {
        "lyapunov/decrease_rate": lyapunov_decrease_rate(rolls[i].states, P),
        "mpc/lyapunov_decrease_rate": lyapunov_decrease_rate(refs["nominal"].states, P),
    }


def _case_rollouts(
    fresh: Callable[[], Any], tc: ExpertRollouts | None, system: System, sim: SimSettings
) -> list[tuple[Rollout, ExpertRollouts]]:
    """The surrogate (a ``fresh()`` policy) from the plotted test cases, one rollout per case
    beside the MPC's (none without test cases)."""
    if tc is None:
        return []
    roll = simulate(fresh(), tc.s0, system, sim)
    return [
        (Rollout(roll.states[i : i + 1], roll.u_c[i : i + 1], roll.u[i : i + 1], roll.dt), tc)
        for i in range(len(tc.s0))
    ]


def _timing_metrics(
    model: torch.nn.Module, fresh: Callable[[], Any], system: System, sim: SimSettings,
    mpc: MPCSettings, eval_settings: EvalSettings, cache_root: str, test_starts: np.ndarray,
    learner: System | None,
) -> dict[str, float]:  # fmt: skip
    """``timing/``, ``latency_ratio`` and ``latency/`` (:func:`time_controllers` from the test
    cases or the first test scenario's starts, :func:`runtime_metrics` on those starts)."""
    starts = np.array(eval_settings.test_cases) if eval_settings.test_cases else test_starts
    timing = time_controllers(
        fresh, system, sim, mpc, starts, eval_settings.timing_runs, cache_root
    )
    out = {f"timing/{k}": v for k, v in timing.items()}
    if timing:
        out["latency_ratio"] = timing["surrogate_step_ms"] / timing["mpc_step_ms"]
    if eval_settings.runtime_latency and eval_settings.timing_runs and timing:
        states = test_starts
        if learner is not None:  # the model's input: the state and a zero estimate
            states = np.hstack([states, np.zeros((len(states), learner.nx - system.nx))])
        out |= runtime_metrics(model, states, timing["mpc_step_ms"])
    return out


def evaluate(
    model: torch.nn.Module,
    P: np.ndarray | None,
    system: System,
    sim: SimSettings,
    mpc: MPCSettings,
    eval_settings: EvalSettings,
    cache: ArtifactCache,
    hull_points: np.ndarray,
    n_jobs: int = 2,
    safety: SafetySettings | None = None,
    learner: System | None = None,
    train_seed: int | None = None,
) -> EvalResult:
    """The surrogate on both splits of the scenario suite, the baselines, plots and timing.

    Metric names (:mod:`pimpcs.simulation.metrics`, ``HEADLINE`` and ``PREFIXES``): the
    headline figures at the top level (the nominal scenario's ``success_rate``, ``safe_rate``,
    ``landing_time``, ``tracking_error``; ``suite_success_rate`` / ``suite_safe_rate``, the
    means over the suite, and ``suite_<rate>_expert_solved`` / ``suite_<rate>_beyond_expert``
    over the scenarios where the MPC lands >= 0.9 of these episodes and the others
    (:func:`~pimpcs.simulation.metrics.expert_split`); ``latency_ratio``),
    ``<scenario>/<metric>`` (test split),
    ``val/<scenario>/<metric>`` and ``val/success_rate`` / ``val/safe_rate`` (validation split),
    ``mpc/<scenario>/<metric>`` for the expert beside, ``lyapunov/``, ``timing/``, ``latency/``.
    ``train_seed``: the run's training seed, whose own episodes a ``per_seed`` split draws.

    ``learner``: the system whose state the model takes where it is not the plant's
    (:class:`~pimpcs.systems.augmented.DisturbanceAugmented`): the model then runs behind the
    offset-free expert's observer (:class:`~pimpcs.expert.estimation.ObservedPolicy`, fresh
    estimators for each simulation), and ``P`` (on the augmented state) enters the plant's
    metrics and baselines as its block on the plant's states (``d = 0``).
    """
    surrogate = SurrogatePolicy(model)

    def fresh() -> Any:
        """The policy of one simulation (behind new estimators where the model takes d_hat)."""
        return surrogate if learner is None else ObservedPolicy(surrogate, learner, mpc)

    P = _plant_P(P, system, learner, safety)
    delta = eval_settings.delta
    splits = eval_settings.draw(system, sim, hull_points, train_seed)  # per_seed: the seed's own
    refs, tc, base = mpc_references(
        system, sim, mpc, eval_settings, cache, splits["test"], n_jobs, P
    )
    test, rolls = benchmark_policy(fresh(), splits["test"], system, mpc, sim, refs, P, delta)
    policy = fresh()
    val, _ = benchmark_policy(policy, splits["val"], system, mpc, sim, None, P, delta)
    metrics: dict[str, float] = {}
    unfiltered = None
    if safety is not None and safety.enabled:
        if P is None:
            raise ValueError("safety=filter needs the Lyapunov profile P")
        # the run's controller is the filtered one; the network alone is logged beside it
        unfiltered = test
        filt = SafetyFilter(policy, system, mpc, P, safety, cache_root=str(cache.root))
        test, rolls = benchmark_filtered(filt, splits["test"], mpc, sim, refs, delta)
        metrics |= _unfiltered_metrics(unfiltered, test)
    metrics |= _split_metrics(test, val)
    # the MPC on every scenario's same test episodes, and the suite split by what it solves
    mpc_metrics, mpc_success, split = _expert_metrics(test, base)
    metrics |= mpc_metrics
    metrics |= _lyapunov_metrics(P, test, splits["test"], rolls, refs)
    cases = _case_rollouts(fresh, tc, system, sim)
    metrics |= _timing_metrics(
        model, fresh, system, sim, mpc, eval_settings, str(cache.root), splits["test"][0].s0,
        learner,
    )  # fmt: skip
    bench = {"split": "test", "scenarios": test, "baselines": base, "delta": delta}
    bench |= {"unfiltered": unfiltered} if unfiltered is not None else {}
    outcomes = episode_outcomes(splits["test"], rolls, system)
    outcomes["mpc_success"] = mpc_success  # the expert on these episodes: the report's split
    outcomes["expert_split"] = split
    starts = {k: np.concatenate([c.s0 for c in v]) for k, v in splits.items() if v}
    visited = {c.name: r.states for c, r in zip(splits["test"], rolls)}
    return EvalResult(metrics, cases, bench, outcomes, starts, visited)


def state_axis(system: System, j: int) -> str:
    """A state's axis title with its unit (``theta [rad]``) where the system names them."""
    units = getattr(system, "state_units", ())
    name = system.state_names[j]
    return f"{name} [{units[j]}]" if j < len(units) and units[j] else name


def plot_case(sur: Rollout, ref: ExpertRollouts, i: int, path: Path, system: System) -> Path:
    """The system's plotted states over time and its phase plane (``plot_components``) with
    the goal box and the state constraints, surrogate vs MPC, for test case ``i``."""
    # matplotlib is imported where used: importing this module does not load it
    # (docs/development.md, Imports)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, r = sur.states[0], ref.states[i]
    t = sur.t
    series = system.plot_series
    fig, ax = plt.subplots(1, len(series) + 1, figsize=(4 * (len(series) + 1), 3.6))
    lo, hi = system.goal_lower, system.goal_upper
    for k, j in enumerate(series):
        ax[k].plot(t, r[:, j], "k-", label="MPC")
        ax[k].plot(t, s[:, j], "C1--", label="surrogate")
        ax[k].set_xlabel("t [s]")
        ax[k].set_ylabel(state_axis(system, j))
        if np.isfinite(lo[j]) and np.isfinite(hi[j]):
            ax[k].axhspan(lo[j], hi[j], color="g", alpha=0.1, label="goal")
    a, b = system.plot_components
    ph = ax[-1]
    ph.plot(r[:, a], r[:, b], "k-", label="MPC")
    ph.plot(s[:, a], s[:, b], "C1--", label="surrogate")
    gx = [np.nan_to_num(v, posinf=1e3, neginf=-1e3) for v in (lo[a], hi[a], lo[b], hi[b])]
    ph.add_patch(plt.Rectangle((gx[0], gx[2]), gx[1] - gx[0], gx[3] - gx[2], color="g", alpha=0.2))
    for j, line in ((a, ph.axvline), (b, ph.axhline)):
        for v in (system.state_lower[j], system.state_upper[j]):
            if np.isfinite(v):
                line(v, color="brown", lw=1)
    ph.set_xlabel(state_axis(system, a))
    ph.set_ylabel(state_axis(system, b))
    ax[0].legend(loc="upper left", bbox_to_anchor=(0.0, -0.22), ncol=3, fontsize=8)
    s0 = ", ".join(f"{v:g}" for v in ref.s0[i])
    fig.suptitle(
        f"{system.name}, test case {i + 1} (eval.test_cases, nominal plant): surrogate vs MPC from "
        f"s0 = [{s0}] (goal box green, constraints brown)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
