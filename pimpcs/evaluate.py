"""Closed-loop evaluation of a surrogate against the MPC (paper's Table I metrics and more).

The surrogate replaces the MPC in the same simulator, all initial states at once. MPC reference
rollouts come from the artifact cache (keyed by dynamics, expert, simulation and initial
states), so sweeps compute them once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pimpcs.cache import ArtifactCache
from pimpcs.data import ExpertRollouts, InitialStateSet, expert_rollouts
from pimpcs.dynamics import QuadrotorParams, SimSettings
from pimpcs.expert import NMPC, MPCSettings
from pimpcs.lyapunov import V
from pimpcs.metrics import landing_metrics
from pimpcs.simulate import Rollout, simulate


@dataclass(frozen=True)
class EvalSettings:
    in_dist: InitialStateSet = field(
        default_factory=lambda: InitialStateSet(kind="random", n=100, seed=2024)
    )
    ood: InitialStateSet | None = None
    test_cases: tuple[tuple[float, ...], ...] = ((2.0, 6.0, 0, 0, 0, 0), (0.0, 5.0, 0, 0, 0, 0))
    timing_runs: int = 3
    plots: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "test_cases", tuple(tuple(map(float, c)) for c in self.test_cases))
        if any(len(c) != 6 for c in self.test_cases):
            raise ValueError("eval.test_cases must be 6-component states")
        if self.timing_runs < 0:
            raise ValueError(f"eval.timing_runs must be >= 0, got {self.timing_runs}")


class SurrogatePolicy:
    """Batch policy ``(B, 6) -> (B, 2)`` from a torch model (inference mode, model dtype)."""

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


def lyapunov_decrease_rate(states: np.ndarray, P: np.ndarray) -> float:
    """Fraction of closed-loop steps with ``V(s_{k+1}) < V(s_k)``."""
    v = V(states, P)
    return float(np.mean(v[:, 1:] < v[:, :-1]))


def _set_metrics(
    policy: SurrogatePolicy, ref: ExpertRollouts, p: QuadrotorParams, sim: SimSettings
) -> tuple[dict[str, float], Rollout]:
    roll = simulate(policy, ref.s0, p, sim)
    m = landing_metrics(roll.states, p.dt_c, reference=ref.states)
    mpc = landing_metrics(ref.states, p.dt_c)
    m |= {f"mpc_{k}": v for k, v in mpc.items()}
    return m, roll


def time_controllers(
    policy: SurrogatePolicy,
    p: QuadrotorParams,
    sim: SimSettings,
    mpc: MPCSettings,
    s0s: np.ndarray,
    runs: int,
) -> dict[str, float]:
    """Per-step latency and CPU time of whole 15 s closed-loop runs, surrogate vs MPC.

    Both run the same simulator from the same single initial state, one after the other, so
    the ratio is meaningful on a noisy machine even where absolute numbers are not.
    """
    expert = NMPC(p, mpc)
    lat: dict[str, list[float]] = {"surrogate": [], "mpc": []}
    cpu: dict[str, list[float]] = {"surrogate": [], "mpc": []}

    def timed(name: str, fn):  # noqa: ANN001, ANN202
        def call(s: np.ndarray) -> np.ndarray:
            t0 = time.perf_counter()
            out = fn(s)
            lat[name].append(time.perf_counter() - t0)
            return out

        return call

    for i in range(runs):
        s0 = s0s[i % len(s0s)][None, :]
        for name, fn in (("surrogate", policy), ("mpc", expert)):
            if name == "mpc":
                expert.reset()
            c0 = time.process_time()
            simulate(timed(name, fn), s0, p, sim)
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


def mpc_references(
    p: QuadrotorParams,
    sim: SimSettings,
    mpc: MPCSettings,
    es: EvalSettings,
    cache: ArtifactCache,
    n_jobs: int = 2,
) -> dict[str, ExpertRollouts]:
    """The MPC rollouts evaluation compares against, from the cache (computed on a miss).

    Keys: ``""`` (in distribution), ``"ood_"`` (if configured), ``"cases"`` (test cases, if
    any). The one place that decides which references an evaluation needs, so a sweep can
    compute them all before its parallel jobs start.
    """
    refs: dict[str, ExpertRollouts] = {}
    sets = [("", es.in_dist)] + ([("ood_", es.ood)] if es.ood is not None else [])
    for prefix, iss in sets:
        refs[prefix], _, _ = expert_rollouts(
            cache, p, mpc, sim, iss.states(), n_jobs, desc=f"MPC references {prefix or 'id_'}"
        )
    if es.test_cases:
        refs["cases"], _, _ = expert_rollouts(
            cache, p, mpc, sim, np.array(es.test_cases), 1, desc="MPC test cases"
        )
    return refs


def evaluate(
    model: torch.nn.Module,
    P: np.ndarray | None,
    p: QuadrotorParams,
    sim: SimSettings,
    mpc: MPCSettings,
    es: EvalSettings,
    cache: ArtifactCache,
    n_jobs: int = 2,
) -> EvalResult:
    policy = SurrogatePolicy(model)
    refs = mpc_references(p, sim, mpc, es, cache, n_jobs)
    metrics: dict[str, float] = {}
    for prefix in ("", "ood_"):
        if prefix not in refs:
            continue
        ref = refs[prefix]
        m, roll = _set_metrics(policy, ref, p, sim)
        metrics |= {prefix + k: v for k, v in m.items()}
        if prefix == "" and P is not None:
            metrics["lyapunov_decrease_rate"] = lyapunov_decrease_rate(roll.states, P)
            metrics["mpc_lyapunov_decrease_rate"] = lyapunov_decrease_rate(ref.states, P)
    cases = []
    if "cases" in refs:
        ref = refs["cases"]
        roll = simulate(policy, ref.s0, p, sim)
        cases = [
            (Rollout(roll.states[i : i + 1], roll.u_c[i : i + 1], roll.u[i : i + 1], roll.dt), ref)
            for i in range(len(ref.s0))
        ]
    timing_starts = np.array(es.test_cases) if es.test_cases else es.in_dist.states()
    metrics |= time_controllers(policy, p, sim, mpc, timing_starts, es.timing_runs)
    return EvalResult(metrics=metrics, cases=cases)


def plot_case(sur: Rollout, ref: ExpertRollouts, i: int, path: Path) -> Path:
    """x, y, theta over time and the x-y path, surrogate vs MPC, for test case ``i``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, r = sur.states[0], ref.states[i]
    t = sur.t
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.6))
    for k, (j, lab) in enumerate([(0, "x [m]"), (1, "y [m]"), (2, "theta [rad]")]):
        ax[k].plot(t, r[:, j], "k-", label="MPC")
        ax[k].plot(t, s[:, j], "C1--", label="surrogate")
        ax[k].set_xlabel("t [s]")
        ax[k].set_ylabel(lab)
    ax[1].axhspan(0, 0.5, color="g", alpha=0.1, label="landing region")
    ax[3].plot(r[:, 0], r[:, 1], "k-", label="MPC")
    ax[3].plot(s[:, 0], s[:, 1], "C1--", label="surrogate")
    ax[3].add_patch(plt.Rectangle((-0.5, 0), 1, 0.5, color="g", alpha=0.2))
    ax[3].axhline(0, color="brown", lw=1)
    ax[3].set_xlabel("x [m]")
    ax[3].set_ylabel("y [m]")
    ax[3].legend(loc="upper right")
    s0 = ", ".join(f"{v:g}" for v in ref.s0[i])
    fig.suptitle(f"test case {i + 1}: s0 = [{s0}]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
