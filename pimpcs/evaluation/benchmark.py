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
import torch

from pimpcs.evaluation.baselines import BASELINES, batch_baseline
from pimpcs.evaluation.safety import SafetyFilter, certificate, episodes_needed, filter_latency
from pimpcs.expert import MPCSettings
from pimpcs.expert.data import ExpertRollouts, expert_rollouts
from pimpcs.simulation.metrics import SCENARIO_METRICS, safes, scenario_metrics, successes
from pimpcs.simulation.scenarios import Case, Realization
from pimpcs.simulation.simulate import Policy, Rollout, SimSettings, simulate
from pimpcs.systems.base import System
from pimpcs.util.cache import ArtifactCache

log = logging.getLogger(__name__)


def run_cases(policy: Policy, cases: list[Case], system: System, sim: SimSettings):
    """Simulate a batch policy on every case at once (one batch of all episodes)."""
    s0 = np.concatenate([c.s0 for c in cases])
    real = Realization.concat([c.real for c in cases])
    roll = simulate(policy, s0, system, sim, real)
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


def episode_outcomes(cases: list[Case], rolls: list[Rollout], system: System) -> dict[str, Any]:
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
                "success": successes(r.states, system).astype(int).tolist(),
                "safe": safes(r.states, system).astype(int).tolist(),
            }
            for c, r in zip(cases, rolls)
        },
    }


def mpc_rollouts(
    cache: ArtifactCache,
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    case: Case,
    n_jobs: int = 2,
) -> ExpertRollouts:
    """The MPC expert on a case's episodes (cached by the realization's digest)."""
    r, _, _ = expert_rollouts(
        cache,
        system,
        mpc,
        sim,
        case.s0,
        n_jobs,
        desc=f"MPC {case.split}/{case.name}",
        real=case.real,
    )
    return r


def case_metrics(
    roll: Rollout | ExpertRollouts,
    system: System,
    mpc: MPCSettings,
    ref: ExpertRollouts | None = None,
    P: np.ndarray | None = None,
    delta: float = 0.05,
) -> dict[str, float]:
    """The scenario metrics of a batch of episodes and their certificate at ``1 - delta``."""
    mpc = mpc.for_system(system)  # the weights of the cost ratio (null: the system's defaults)
    m = scenario_metrics(
        roll.states,
        roll.u_c,
        roll.u,
        system,
        mpc.q,
        mpc.r,
        reference=None if ref is None else (ref.states, ref.u_c),
        P=P,
    )
    return m | certificate(successes(roll.states, system), safes(roll.states, system), delta)


def baselines(
    cache: ArtifactCache,
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    cases: list[Case],
    P: np.ndarray | None,
    n_jobs: int = 2,
    delta: float = 0.05,
) -> dict[str, dict[str, dict[str, float]]]:
    """``{baseline: {scenario: metrics}}`` for MPC, LQR and zero correction, cached."""
    refs = {c.name: mpc_rollouts(cache, system, mpc, sim, c, n_jobs) for c in cases}

    def produce() -> dict:
        out: dict[str, dict[str, dict[str, float]]] = {
            "mpc": {
                c.name: case_metrics(refs[c.name], system, mpc, refs[c.name], P, delta)
                for c in cases
            }
        }
        for b in BASELINES[1:]:
            m = mpc.for_system(system)
            rolls = run_cases(batch_baseline(b, system, m.q, m.r), cases, system, sim)
            out[b] = {
                c.name: case_metrics(r, system, mpc, refs[c.name], P, delta)
                for c, r in zip(cases, rolls)
            }
        return out

    settings = {
        "format": 2,
        "delta": delta,
        "dynamics": system,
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
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    refs: dict[str, ExpertRollouts] | None = None,
    P: np.ndarray | None = None,
    delta: float = 0.05,
) -> tuple[dict[str, dict[str, float]], list[Rollout]]:
    """``{scenario: metrics}`` of a batch policy (against the MPC's episodes where given)."""
    rolls = run_cases(policy, cases, system, sim)
    refs = refs or {}
    return {
        c.name: case_metrics(r, system, mpc, refs.get(c.name), P, delta)
        for c, r in zip(cases, rolls)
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
    flying steps at which the MPC acted), ``fallback_failures`` (fallback MPC solves that
    failed, handled by the filter's stated rule) and per-step latency on single episodes, the
    check's time apart from the fallback's (:func:`~pimpcs.evaluation.safety.filter_latency`)."""
    filt.reset()
    system = filt.system
    res, rolls = benchmark_policy(filt, cases, system, mpc, sim, refs, filt.P, delta)
    i = 0
    for c in cases:  # the episodes of each case are consecutive rows of the one batch
        rows = slice(i, i + len(c.s0))
        res[c.name]["fallback_rate"] = filt.fallback_rate(rows)
        res[c.name]["fallback_failures"] = float(filt.fallback_failures(rows))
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
    extra = (
        "fallback_rate",
        "fallback_failures",
        "filter_step_ms_mean",
        "filter_step_ms_p99",
        "filter_check_us_mean",
        "fallback_ms_mean",
    )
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


class ControllerPolicy:
    """A loaded TorchScript controller as a batch policy ``(B, nx) -> (B, nu)`` that records
    the episodes (rows of the batch it first sees after :meth:`reset`) in which it returned a
    non-finite value: such an episode fails, and :func:`pimpcs.cli.commands.run_benchmark`
    reports it as ``nonfinite_rate`` with a warning, never as a silent zero violation."""

    def __init__(self, model: Any, nu: int, source: Path) -> None:
        self.model, self.nu, self.source = model, nu, source
        self.reset()

    def reset(self) -> None:
        self._rows: np.ndarray | None = None
        self.nonfinite_calls = 0

    def __call__(self, s: np.ndarray) -> np.ndarray:
        s = np.atleast_2d(np.asarray(s, dtype=float))
        try:
            with torch.inference_mode():
                u = self.model(torch.as_tensor(s, dtype=torch.float32)).double().numpy()
        except Exception as e:  # a controller that raises: name the file, one line
            raise ValueError(
                f"{self.source}: the controller raised on a batch of shape {s.shape}: "
                f"{type(e).__name__}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
            ) from None
        u = u.reshape(len(s), self.nu) if u.size == len(s) * self.nu else u
        bad = ~np.isfinite(u).reshape(len(s), -1).all(1)
        if self._rows is None:
            self._rows = np.zeros(len(s), bool)
        if bad.any():
            self.nonfinite_calls += 1
            if len(bad) == len(self._rows):
                self._rows |= bad
        return u

    def nonfinite_rows(self) -> np.ndarray:
        """Per row of the batch: whether the controller ever returned a non-finite value."""
        return np.zeros(0, bool) if self._rows is None else self._rows.copy()


def _probe(model: Any, pt: Path, system: System) -> None:
    """The controller's output on a probe batch of the system's states is (batch, nu)."""
    b = 3
    probe = np.zeros((b, system.nx)) + np.linspace(-0.01, 0.01, b)[:, None]  # near the origin
    try:
        with torch.inference_mode():
            out = model(torch.as_tensor(probe, dtype=torch.float32))
    except Exception as e:
        msg = str(e).strip().splitlines()
        raise ValueError(
            f"{pt}: the controller fails on a probe batch of shape ({b}, {system.nx}) "
            f"(batch, nx of {system.name}): {type(e).__name__}: {msg[-1] if msg else ''}"
        ) from None
    shape = tuple(getattr(out, "shape", ()))
    if not isinstance(out, torch.Tensor) or shape != (b, system.nu):
        raise ValueError(
            f"{pt}: on a probe batch of shape ({b}, {system.nx}) the controller returns "
            f"{type(out).__name__} of shape {shape}; expected a tensor of shape (batch, nu) = "
            f"({b}, {system.nu}) for {system.name}"
        )


def _leaves(d: dict, prefix: str = "") -> dict[str, Any]:
    """``{"a.b": v}`` for ``{"a": {"b": v}}``: nested parameters (an augmented system's base
    plant's) as dotted keys."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _leaves(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def load_controller(controller_dir: Path, system: System) -> ControllerPolicy:
    """The TorchScript controller of an exported folder, checked against ``system.json``.

    The folder's system must be the configured plant (same control law constants), or the
    benchmark would simulate a different closed loop than the one the controller was made for.
    ``controller.pt`` must load as TorchScript and return (batch, nu) on a probe batch; every
    failure is a ValueError naming the file and what was expected.
    """
    pt, sj = controller_dir / "controller.pt", controller_dir / "system.json"
    for f in (pt, sj):
        if not f.is_file():
            raise FileNotFoundError(f"controller_dir={controller_dir}: missing {f.name}")
    try:
        sysd = json.loads(sj.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(
            f"{sj}: not valid JSON ({e}); expected the system description an export writes "
            f"(keys model, dt_c, u_e, K, u_lower, u_upper, params)"
        ) from None
    if not isinstance(sysd, dict):
        raise ValueError(
            f"{sj}: expected a JSON object naming the system (keys model, dt_c, u_e, K, ...), "
            f"got {type(sysd).__name__}"
        )
    ours = system.system_dict()
    if "observer" in sysd and not isinstance(sysd["observer"], dict):
        raise ValueError(
            f"{sj}: 'observer' must be an object (the disturbance observer an export writes: "
            f"keys inputs, gain, ...), got {type(sysd['observer']).__name__} "
            f"{str(sysd['observer'])[:60]!r}"
        )
    if sysd.get("model") != ours["model"] and "observer" in sysd:
        raise ValueError(
            f"{sj}: the controller takes the state and a disturbance estimate "
            f"({sysd['observer'].get('inputs')}), the configured one the state of "
            f"{ours['model']!r}; benchmark it with learner.inputs=disturbance and its "
            "learner.disturbance_bound (e.g. +experiment=offset_free_surrogate)"
        )
    if sysd.get("model") != ours["model"]:
        raise ValueError(
            f"{sj}: the controller is for system {sysd.get('model')!r}, the configured dynamics "
            f"is {ours['model']!r}; benchmark it with dynamics={sysd.get('model')}"
        )
    for k in ("nx", "nu", "state", "input"):  # the sizes and names the controller was made for
        if k in sysd and sysd[k] != ours.get(k):
            raise ValueError(
                f"{sj}: {k}={sysd[k]!r} disagrees with the configured {ours['model']!r} "
                f"({k}={ours.get(k)!r}): the controller was exported for another state or input"
            )
    params = sysd.get("params", {})
    if not isinstance(params, dict):
        raise ValueError(f"{sj}: 'params' must be an object of the system's parameters")
    checks = [(k, sysd.get(k), ours[k]) for k in ("dt_c", "u_e", "K", "u_lower", "u_upper")]
    theirs_params = _leaves(params)
    checks += [(f"params.{k}", theirs_params.get(k), v) for k, v in _leaves(ours["params"]).items()]
    for k, theirs, mine in checks:
        if theirs is None:
            raise ValueError(f"{sj}: missing key {k!r}")
        try:
            a = np.asarray(theirs, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{sj}: {k}={theirs!r} is not numeric") from None
        b = np.asarray(mine, dtype=float)
        if a.shape != b.shape or not np.allclose(a, b, rtol=1e-6, equal_nan=True):
            raise ValueError(
                f"{sj}: {k}={theirs} differs from the configured dynamics ({mine}); "
                f"benchmark it with matching dynamics.* overrides"
            )
    try:
        model = torch.jit.load(str(pt)).eval()
    except Exception as e:
        msg = str(e).strip().splitlines()
        raise ValueError(
            f"{pt}: not a TorchScript module ({type(e).__name__}: {msg[0] if msg else ''}); "
            f"expected torch.jit.save(torch.jit.script(model), 'controller.pt')"
        ) from None
    _probe(model, pt, system)
    return ControllerPolicy(model, system.nu, pt)
