"""The paper's closed-loop metrics, defined once, on batches of trajectories of any system.

``states`` arrays are (B, T+1, nx) sampled every ``dt`` seconds, sample 0 at t = 0. Success
is the system's goal set (reached and kept to the end), safety its state constraints; the
names keep the paper's words (``landing_time`` is the first entry into the goal set).
"""

from __future__ import annotations

import numpy as np

from pimpcs.systems.base import System, quadratic_form, satisfied, violation


def successes(states: np.ndarray, system: System) -> np.ndarray:
    """Reached the goal set within the horizon and stayed in it to the end (bool, (B,))."""
    inside = system.in_goal(states)
    # Stays to the end <=> every sample from some k on is inside <=> the final sample is inside
    # and the last outside sample comes before it; a suffix-all over the boolean array.
    suffix_all = np.flip(np.logical_and.accumulate(np.flip(inside, -1), -1), -1)
    return suffix_all.any(-1)


def safes(states: np.ndarray, system: System) -> np.ndarray:
    """No sample outside the state constraints in the whole run (bool, (B,))."""
    return satisfied(states, system).all(-1)


def first_entry_time(states: np.ndarray, dt: float, system: System) -> np.ndarray:
    """Time of the first sample in the goal set (NaN where never inside), (B,)."""
    inside = system.in_goal(states)
    t = np.argmax(inside, -1).astype(float) * dt
    t[~inside.any(-1)] = np.nan
    return t


def tracking_errors(states: np.ndarray, reference: np.ndarray, system: System) -> np.ndarray:
    """Per-run time-averaged distance of the error components to the MPC's, (B,)."""
    if states.shape != reference.shape:
        raise ValueError(f"shape mismatch {states.shape} vs reference {reference.shape}")
    idx = list(system.error_components)
    return np.linalg.norm(states[..., idx] - reference[..., idx], axis=-1).mean(-1)


def landing_metrics(
    states: np.ndarray,
    dt: float,
    system: System,
    reference: np.ndarray | None = None,
) -> dict[str, float]:
    """Success rate, safe rate, mean landing time and mean tracking error (paper's Table I).

    Landing time and tracking error are averaged over successful runs only (NaN if none).
    """
    ok = successes(states, system)
    out = {
        "success_rate": float(ok.mean()),
        "safe_rate": float(safes(states, system).mean()),
        "landing_time": float(np.nanmean(first_entry_time(states, dt, system)[ok]))
        if ok.any()
        else float("nan"),
    }
    if reference is not None:
        err = tracking_errors(states, reference, system)
        out["tracking_error"] = float(err[ok].mean()) if ok.any() else float("nan")
    return out


def episode_cost(
    states: np.ndarray, u_c: np.ndarray, q: tuple[float, ...], r: tuple[float, ...]
) -> np.ndarray:
    """The MPC's stage cost summed over the closed loop, ``sum_k s_k'Q s_k + u_c,k'R u_c,k``."""
    s = states[:, :-1]
    return (s**2 @ np.asarray(q)).sum(-1) + (u_c**2 @ np.asarray(r)).sum(-1)


def scenario_metrics(
    states: np.ndarray,
    u_c: np.ndarray,
    u: np.ndarray,
    system: System,
    q: tuple[float, ...],
    r: tuple[float, ...],
    reference: tuple[np.ndarray, np.ndarray] | None = None,
    P: np.ndarray | None = None,
) -> dict[str, float]:
    """The rates of :func:`landing_metrics` and continuous metrics beside them.

    - ``landing_time_p50`` / ``_p90``: percentiles of the first entry over successful runs;
    - ``max_violation``: the largest violation of a state constraint over all runs and samples;
    - ``final_error``: mean distance of the final error components to the origin (the goal);
    - ``control_effort``: mean over runs of the RMS deviation of the inputs from ``u_e``;
    - with ``reference = (states, u_c)`` of the MPC from the same starts under the same
      perturbations: ``tracking_error`` and ``cost_ratio``, the mean over runs of the closed-loop
      cost (:func:`episode_cost`) divided by the MPC's;
    - with ``P``: ``v_nondecrease``, the fraction of steps where ``V = s'Ps`` does not decrease.
    """
    ref_states = None if reference is None else reference[0]
    dt = system.dt_c
    out = landing_metrics(states, dt, system, ref_states)
    ok = successes(states, system)
    t = first_entry_time(states, dt, system)[ok]
    for pct in (50, 90):
        out[f"landing_time_p{pct}"] = float(np.percentile(t, pct)) if ok.any() else float("nan")
    out["max_violation"] = float(max(0.0, float(violation(states, system).max())))
    out["final_error"] = float(system.error(states[:, -1]).mean())
    out["control_effort"] = float(np.sqrt(((u - system.u_e) ** 2).sum(-1).mean(-1)).mean())
    if reference is not None:
        j = episode_cost(states, u_c, q, r)
        j_ref = episode_cost(reference[0], reference[1], q, r)
        out["cost_ratio"] = float(np.mean(j / np.maximum(j_ref, 1e-12)))
    if P is not None:
        v = quadratic_form(states, P)
        out["v_nondecrease"] = float(np.mean(v[:, 1:] >= v[:, :-1]))
    return out


# The suite split by what the expert does: a scenario is *expert-solved* where
# the MPC lands at least EXPERT_SOLVED of the same test episodes the run was scored on (its
# ``mpc/<scenario>/success_rate``, measured in the run), else *beyond the expert*. The headline
# ``suite_<rate>`` mixes the two; ``suite_<rate>_expert_solved`` is the imitation question (does
# the surrogate do what its expert does?), ``suite_<rate>_beyond_expert`` a different one (does
# it do what its expert cannot, e.g. the delay scenario?), each the mean over its scenarios
# (undefined, not logged, where it has none).
EXPERT_SOLVED = 0.9
SUITE_SPLITS = ("expert_solved", "beyond_expert")


def expert_split(
    mpc_success: dict[str, float], threshold: float = EXPERT_SOLVED
) -> dict[str, list[str]]:
    """``{"expert_solved": [...], "beyond_expert": [...]}``: the scenarios (sorted) where the
    MPC's success rate ``mpc_success[scenario]`` is ``>= threshold``, and the others."""
    solved = sorted(k for k, v in mpc_success.items() if v >= threshold)
    return {"expert_solved": solved, "beyond_expert": sorted(set(mpc_success) - set(solved))}


def split_means(
    per: dict[str, dict[str, float]],
    split: dict[str, list[str]],
    rates: tuple[str, ...] = ("success_rate", "safe_rate"),
) -> dict[str, float]:
    """``suite_<rate>_<part>``: the mean of each scenario's ``rate`` over each part of
    :func:`expert_split` (a part without scenarios is left out)."""
    out = {}
    for part, names in split.items():
        for k in rates:
            vals = [per[n][k] for n in names if n in per]
            if vals:
                out[f"suite_{k}_{part}"] = float(np.mean(vals))
    return out


# The nominal scenario's figures that a run also shows at the top level (the paper's evaluation).
NOMINAL_HEADLINE = ("success_rate", "safe_rate", "landing_time", "tracking_error")
# The headline metrics: a run's only metrics without a prefix (test split), in the order the
# logs, the reports and the MLflow runs table show them. ``latency_ratio``: the surrogate's
# median step time over the MPC's, measured in the same process (< 1: faster).
HEADLINE = (
    *NOMINAL_HEADLINE,
    "suite_success_rate",
    "suite_safe_rate",
    "suite_success_rate_expert_solved",
    "suite_success_rate_beyond_expert",
    "suite_safe_rate_expert_solved",
    "suite_safe_rate_beyond_expert",
    "latency_ratio",
)
# What a run logs under each prefix (docs/tracking.md shows the table).
PREFIXES = {
    "<scenario>/": "the scenario's metrics on the test split (SCENARIO_METRICS)",
    "val/": "the validation split: val/success_rate, val/safe_rate, val/<scenario>/<metric>",
    "mpc/": "the MPC expert on the same episodes: mpc/<scenario>/<metric>",
    "unfiltered/": "with a safety filter: the network alone, per scenario",
    "filter/": "the safety filter: fallback_rate",
    "lyapunov/": "the Lyapunov profile: fit_objective, fit_decrease_rate, decrease_rate",
    "timing/": "step and run times of surrogate and MPC",
    "latency/": "per-runtime latency of the deployable controller",
    "train/": "losses per epoch (loss, L1, ...), epochs, wall_s",
    "data/": "the dataset: n_tuples, n_aux, failed expert trajectories, infeasible samples",
    "dagger/": "per aggregation round (step = round) and totals",
    "diag/": "per loss term: value, gradient norm, share and cosine (step = epoch)",
    "model/": "n_parameters",
}
# Per-scenario metrics in the order the benchmark tables show them.
SCENARIO_METRICS = (
    "success_rate",
    "safe_rate",
    "success_lcb",
    "safe_lcb",
    "cost_ratio",
    "max_violation",
    "final_error",
    "control_effort",
    "landing_time",
    "landing_time_p50",
    "landing_time_p90",
    "tracking_error",
    "v_nondecrease",
)
