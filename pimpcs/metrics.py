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


# The headline metrics, in the order the logs and reports show them.
HEADLINE = (
    "success_rate",
    "safe_rate",
    "landing_time",
    "tracking_error",
    "ood_success_rate",
    "ood_safe_rate",
    "lyapunov_decrease_rate",
    "surrogate_step_ms",
    "mpc_step_ms",
)
