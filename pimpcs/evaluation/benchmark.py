"""The scenario benchmark: any controller and the baselines on the same episodes.

    python -m pimpcs.benchmark controller_dir=DIR [out=FILE] [split=test] [scenario=[...]]

benchmarks an exported controller folder (``controller.pt`` TorchScript + ``system.json``, from
pimpcs or not) on every scenario of the suite, prints a markdown table and writes JSON shaped
``{"scenarios": {name: {metric: value}}, "baselines": {baseline: {name: {metric: value}}}}``
(default ``DIR/benchmark.json``). Baselines (MPC, LQR, zero correction) are computed once per
suite and cached, like the MPC's reference rollouts each scenario's ``cost_ratio`` needs.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from pimpcs.evaluation.baselines import BASELINES, batch_baseline
from pimpcs.evaluation.safety import SafetyFilter, certificate, filter_latency
from pimpcs.expert import MPCSettings
from pimpcs.expert.data import ExpertRollouts, expert_rollouts
from pimpcs.simulation.metrics import SCENARIO_METRICS, safes, scenario_metrics, successes
from pimpcs.simulation.scenarios import Case, Realization
from pimpcs.simulation.simulate import Policy, Rollout, SimSettings, simulate
from pimpcs.systems.base import System
from pimpcs.util.cache import ArtifactCache

log = logging.getLogger(__name__)


def run_cases(policy: Policy, cases: list[Case], p: System, sim: SimSettings):
    """Simulate a batch policy on every case at once (one batch of all episodes)."""
    s0 = np.concatenate([c.s0 for c in cases])
    real = Realization.concat([c.real for c in cases])
    roll = simulate(policy, s0, p, sim, real)
    out, i = [], 0
    for c in cases:
        j = i + len(c.s0)
        out.append(Rollout(roll.states[i:j], roll.u_c[i:j], roll.u[i:j], roll.dt))
        i = j
    return out


def episode_key(case: Case) -> str:
    """sha256 of a case's starts and realization: two runs met the same episodes, in the same
    order, if and only if (up to hash collisions) their keys are equal."""
    h = hashlib.sha256(np.ascontiguousarray(case.s0, dtype=float).tobytes())
    h.update(case.real.digest().encode())
    return h.hexdigest()


def episode_outcomes(cases: list[Case], rolls: list[Rollout], p: System) -> dict[str, Any]:
    """Per-episode outcomes of a split, what a report pairs across controllers (a run's
    ``outcomes.json``): ``{"format": 1, "split": ..., "scenarios": {name: {"key", "n",
    "success", "safe"}}}``, ``success`` / ``safe`` 0/1 per episode in episode order and ``key``
    the episodes' :func:`episode_key`."""
    return {
        "format": 1,
        "split": cases[0].split if cases else None,
        "scenarios": {
            c.name: {
                "key": episode_key(c),
                "n": len(c.s0),
                "success": successes(r.states, p).astype(int).tolist(),
                "safe": safes(r.states, p).astype(int).tolist(),
            }
            for c, r in zip(cases, rolls)
        },
    }


def mpc_rollouts(
    cache: ArtifactCache,
    p: System,
    mpc: MPCSettings,
    sim: SimSettings,
    case: Case,
    n_jobs: int = 2,
) -> ExpertRollouts:
    """The MPC expert on a case's episodes (cached by the realization's digest)."""
    r, _, _ = expert_rollouts(
        cache, p, mpc, sim, case.s0, n_jobs, desc=f"MPC {case.split}/{case.name}", real=case.real
    )
    return r


def case_metrics(
    roll: Rollout | ExpertRollouts,
    p: System,
    mpc: MPCSettings,
    ref: ExpertRollouts | None = None,
    P: np.ndarray | None = None,
    delta: float = 0.05,
) -> dict[str, float]:
    """The scenario metrics of a batch of episodes and their certificate at ``1 - delta``."""
    mpc = mpc.for_system(p)  # the weights of the cost ratio (null: the system's defaults)
    m = scenario_metrics(
        roll.states,
        roll.u_c,
        roll.u,
        p,
        mpc.q,
        mpc.r,
        reference=None if ref is None else (ref.states, ref.u_c),
        P=P,
    )
    return m | certificate(successes(roll.states, p), safes(roll.states, p), delta)


def baselines(
    cache: ArtifactCache,
    p: System,
    mpc: MPCSettings,
    sim: SimSettings,
    cases: list[Case],
    P: np.ndarray | None,
    n_jobs: int = 2,
    delta: float = 0.05,
) -> dict[str, dict[str, dict[str, float]]]:
    """``{baseline: {scenario: metrics}}`` for MPC, LQR and zero correction, cached."""
    refs = {c.name: mpc_rollouts(cache, p, mpc, sim, c, n_jobs) for c in cases}

    def produce() -> dict:
        out: dict[str, dict[str, dict[str, float]]] = {
            "mpc": {
                c.name: case_metrics(refs[c.name], p, mpc, refs[c.name], P, delta) for c in cases
            }
        }
        for b in BASELINES[1:]:
            m = mpc.for_system(p)
            rolls = run_cases(batch_baseline(b, p, m.q, m.r), cases, p, sim)
            out[b] = {
                c.name: case_metrics(r, p, mpc, refs[c.name], P, delta)
                for c, r in zip(cases, rolls)
            }
        return out

    settings = {
        "format": 2,
        "delta": delta,
        "dynamics": p,
        "expert": mpc,
        "sim": sim,
        "cases": [[c.name, c.split, c.s0, c.real.digest()] for c in cases],
        "P": P,
    }
    value, _, _ = cache.get_or_create(
        "baselines",
        settings,
        produce,
        lambda v, d: (d / "baselines.json").write_text(json.dumps(v, indent=1)),
        lambda d: json.loads((d / "baselines.json").read_text()),
    )
    return value


def benchmark_policy(
    policy: Policy,
    cases: list[Case],
    p: System,
    mpc: MPCSettings,
    sim: SimSettings,
    refs: dict[str, ExpertRollouts] | None = None,
    P: np.ndarray | None = None,
    delta: float = 0.05,
) -> tuple[dict[str, dict[str, float]], list[Rollout]]:
    """``{scenario: metrics}`` of a batch policy (against the MPC's episodes where given)."""
    rolls = run_cases(policy, cases, p, sim)
    refs = refs or {}
    return {
        c.name: case_metrics(r, p, mpc, refs.get(c.name), P, delta) for c, r in zip(cases, rolls)
    }, rolls


def benchmark_filtered(
    filt: SafetyFilter,
    cases: list[Case],
    mpc: MPCSettings,
    sim: SimSettings,
    refs: dict[str, ExpertRollouts] | None = None,
    delta: float = 0.05,
) -> tuple[dict[str, dict[str, float]], list[Rollout]]:
    """The filtered controller on every case: its metrics, ``fallback_rate`` (fraction of the
    flying steps at which the MPC acted) and per-step latency on single episodes."""
    filt.reset()
    p = filt.p
    res, rolls = benchmark_policy(filt, cases, p, mpc, sim, refs, filt.P, delta)
    i = 0
    for c in cases:  # the episodes of each case are consecutive rows of the one batch
        res[c.name]["fallback_rate"] = filt.fallback_rate(slice(i, i + len(c.s0)))
        i += len(c.s0)
    for c in cases:
        k = min(filt.st.timing_episodes, len(c.s0))
        if k:
            res[c.name] |= filter_latency(filt, c.s0[:k], c.real.take(np.arange(k)), sim)
    filt.reset()
    return res, rolls


def to_json(result: dict[str, Any]) -> str:
    """JSON with NaN (a rate's landing time when nothing landed) written as null."""

    def clean(o: Any) -> Any:
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, float) and not math.isfinite(o):
            return None
        return o

    return json.dumps(clean(result), indent=1)


def _fmt(v: float | None, metric: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{v:.2f}" if metric.endswith("rate") or "time" in metric else f"{v:.3g}"


# The printed table: the per-scenario metrics less the means that the percentiles and
# cost_ratio already say (landing_time, tracking_error stay in the JSON).
TABLE_METRICS = tuple(m for m in SCENARIO_METRICS if m not in ("landing_time", "tracking_error"))


def markdown(result: dict[str, Any], label: str = "controller", split: str = "test") -> str:
    """One row per (scenario, controller): the controller first, then each baseline."""
    extra = ("fallback_rate", "filter_step_ms_mean", "filter_step_ms_p99")
    cols = list(TABLE_METRICS)
    cols += [e for e in extra if any(e in m for m in result["scenarios"].values())]
    head = ["scenario", "controller", *cols]
    lines = [
        f"Scenario benchmark, {split} split (episodes never used for training, tuning or "
        f"early stopping)"
        if split == "test"
        else f"Scenario benchmark, {split} split",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for name, m in result["scenarios"].items():
        rows = [(label, m)]
        if "unfiltered" in result:  # the same controller without its safety filter
            rows.append((f"{label}, unfiltered", result["unfiltered"].get(name, {})))
        rows += [(b, result["baselines"][b].get(name, {})) for b in result["baselines"]]
        for who, mm in rows:
            cells = [name, who] + [_fmt(mm.get(c), c) for c in cols]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def certificate_summary(result: dict[str, Any], delta: float, target: float) -> str:
    """Per scenario: the bounds at ``1 - delta`` and the episodes a bound of ``target`` needs
    at the observed rate (``-`` where the observed rate is at or below the target)."""
    from pimpcs.evaluation.safety import episodes_needed

    lines = [
        f"Certificate (exact Clopper-Pearson, confidence {1 - delta:.2f}): lower bounds on the "
        f"success and safe probabilities; episodes for a bound of {target}",
    ]
    for name, m in result["scenarios"].items():
        n = int(m.get("n_episodes", 0))
        need = [episodes_needed(target, delta, m[k]) for k in ("success_rate", "safe_rate")]
        need_s = ["-" if x < 0 else str(x) for x in need]
        lines.append(
            f"  {name}: success >= {m['success_lcb']:.3f}, safe >= {m['safe_lcb']:.3f} "
            f"from {n} episodes; for {target}: {need_s[0]} (success), {need_s[1]} (safe)"
        )
    return "\n".join(lines)


def load_controller(controller_dir: Path, p: System) -> Policy:
    """The TorchScript controller of an exported folder, checked against ``system.json``.

    The folder's system must be the configured plant (same control law constants), or the
    benchmark would simulate a different closed loop than the one the controller was made for.
    """
    import torch

    pt, sj = controller_dir / "controller.pt", controller_dir / "system.json"
    for f in (pt, sj):
        if not f.is_file():
            raise FileNotFoundError(f"controller_dir={controller_dir}: missing {f.name}")
    sysd = json.loads(sj.read_text())
    ours = p.system_dict()
    if sysd.get("model") != ours["model"]:
        raise ValueError(
            f"{sj}: the controller is for system {sysd.get('model')!r}, the configured dynamics "
            f"is {ours['model']!r}; benchmark it with dynamics={sysd.get('model')}"
        )
    checks = [(k, sysd.get(k), ours[k]) for k in ("dt_c", "u_e", "K", "u_lower", "u_upper")]
    checks += [(f"params.{k}", sysd.get("params", {}).get(k), v) for k, v in ours["params"].items()]
    for k, theirs, mine in checks:
        if theirs is None:
            raise ValueError(f"{sj}: missing key {k!r}")
        a = np.asarray(theirs, dtype=float)
        b = np.asarray(mine, dtype=float)
        if a.shape != b.shape or not np.allclose(a, b, rtol=1e-6, equal_nan=True):
            raise ValueError(
                f"{sj}: {k}={theirs} differs from the configured dynamics ({mine}); "
                f"benchmark it with matching dynamics.* overrides"
            )
    model = torch.jit.load(str(pt)).eval()

    def policy(s: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return model(torch.as_tensor(s, dtype=torch.float32)).double().numpy()

    return policy
