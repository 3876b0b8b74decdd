"""The paper's closed-loop metrics, defined once, on batches of trajectories.

``states`` arrays are (B, T+1, 6) sampled every ``dt`` seconds, sample 0 at t = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LandingRegion:
    """Landing pad ``(x, y) in [x_lo, x_hi] x [y_lo, y_hi]`` (paper: [-0.5,0.5] x [0,0.5])."""

    x_lo: float = -0.5
    x_hi: float = 0.5
    y_lo: float = 0.0
    y_hi: float = 0.5

    def contains(self, states: np.ndarray) -> np.ndarray:
        x, y = states[..., 0], states[..., 1]
        return (x >= self.x_lo) & (x <= self.x_hi) & (y >= self.y_lo) & (y <= self.y_hi)


def successes(states: np.ndarray, region: LandingRegion = LandingRegion()) -> np.ndarray:
    """Reached the region within the horizon and stayed in it to the end (bool, (B,))."""
    inside = region.contains(states)
    # Stays to the end <=> every sample from some k on is inside <=> the final sample is inside
    # and the last outside sample comes before it; a suffix-all over the boolean array.
    suffix_all = np.flip(np.logical_and.accumulate(np.flip(inside, -1), -1), -1)
    return suffix_all.any(-1)


def safes(states: np.ndarray) -> np.ndarray:
    """No sample below the ground (y < 0) in the whole run (bool, (B,))."""
    return ~(states[..., 1] < 0).any(-1)


def first_entry_time(states: np.ndarray, dt: float, region: LandingRegion = LandingRegion()):
    """Time of the first sample in the region (NaN where never inside), (B,)."""
    inside = region.contains(states)
    t = np.argmax(inside, -1).astype(float) * dt
    t[~inside.any(-1)] = np.nan
    return t


def tracking_errors(states: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per-run time-averaged ``eps(k) = ||(x, y)(k) - (x, y)_MPC(k)||``, (B,)."""
    if states.shape != reference.shape:
        raise ValueError(f"shape mismatch {states.shape} vs reference {reference.shape}")
    return np.linalg.norm(states[..., :2] - reference[..., :2], axis=-1).mean(-1)


def landing_metrics(
    states: np.ndarray,
    dt: float,
    reference: np.ndarray | None = None,
    region: LandingRegion = LandingRegion(),
) -> dict[str, float]:
    """Success rate, safe rate, mean landing time and mean tracking error (paper's Table I).

    Landing time and tracking error are averaged over successful runs only (NaN if none).
    """
    ok = successes(states, region)
    out = {
        "success_rate": float(ok.mean()),
        "safe_rate": float(safes(states).mean()),
        "landing_time": float(np.nanmean(first_entry_time(states, dt, region)[ok]))
        if ok.any()
        else float("nan"),
    }
    if reference is not None:
        err = tracking_errors(states, reference)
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
    dt: float,
    u_e: np.ndarray,
    q: tuple[float, ...],
    r: tuple[float, ...],
    reference: tuple[np.ndarray, np.ndarray] | None = None,
    P: np.ndarray | None = None,
    region: LandingRegion = LandingRegion(),
) -> dict[str, float]:
    """The rates of :func:`landing_metrics` and continuous metrics beside them.

    - ``landing_time_p50`` / ``_p90``: percentiles of the first entry over successful runs;
    - ``max_violation``: deepest violation of ``y >= 0`` over all runs and samples (m);
    - ``final_error``: mean distance of the final (x, y) to the target (0, 0) (m);
    - ``control_effort``: mean over runs of the RMS deviation of the rotor thrusts from hover (N);
    - with ``reference = (states, u_c)`` of the MPC from the same starts under the same
      perturbations: ``tracking_error`` and ``cost_ratio``, the mean over runs of the closed-loop
      cost (:func:`episode_cost`) divided by the MPC's;
    - with ``P``: ``v_nondecrease``, the fraction of steps where ``V = s'Ps`` does not decrease.
    """
    ref_states = None if reference is None else reference[0]
    out = landing_metrics(states, dt, ref_states, region)
    ok = successes(states, region)
    t = first_entry_time(states, dt, region)[ok]
    for pct in (50, 90):
        out[f"landing_time_p{pct}"] = float(np.percentile(t, pct)) if ok.any() else float("nan")
    out["max_violation"] = float(max(0.0, -float(states[..., 1].min())))
    out["final_error"] = float(np.linalg.norm(states[:, -1, :2], axis=-1).mean())
    out["control_effort"] = float(np.sqrt(((u - u_e) ** 2).sum(-1).mean(-1)).mean())
    if reference is not None:
        j = episode_cost(states, u_c, q, r)
        j_ref = episode_cost(reference[0], reference[1], q, r)
        out["cost_ratio"] = float(np.mean(j / np.maximum(j_ref, 1e-12)))
    if P is not None:
        v = np.einsum("...i,ij,...j->...", states, P, states)
        out["v_nondecrease"] = float(np.mean(v[:, 1:] >= v[:, :-1]))
    return out


# The headline metrics, in the order the logs and reports show them.
HEADLINE = (
    "success_rate",
    "safe_rate",
    "landing_time",
    "tracking_error",
    "ood_success_rate",
    "ood_safe_rate",
    "lyapunov_decrease_rate",
    "all/success_rate",
    "all/safe_rate",
    "val/success_rate",
    "val/safe_rate",
    "surrogate_step_ms",
    "mpc_step_ms",
)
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
