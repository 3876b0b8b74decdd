"""Power of the crossed (seeds, episodes) design: the t quantiles of a two-sided test at
``alpha`` with power ``power``, and the minimum detectable difference in rate (:func:`mde`,
the planning formula; :func:`pimpcs.analysis.inference.compare` reports a comparison's own).
"""

from __future__ import annotations

import math

from scipy import stats

ALPHA, POWER = 0.05, 0.8


def t_quantiles(alpha: float, power: float, df: float) -> tuple[float, float]:
    """``(t_{1-alpha/2, df}, t_{power, df})``: the two-sided test's and the power's quantiles."""
    return float(stats.t.ppf(1 - alpha / 2, df)), float(stats.t.ppf(power, df))


def mde(
    n_seeds: int,
    n_episodes: int,
    var_seed: float,
    var_binomial: float,
    var_episode: float = 0.0,
    alpha: float = ALPHA,
    power: float = POWER,
    paired: bool = True,
) -> float:
    """The minimum detectable difference in rate of a crossed design (power calculation).

    ``var_seed``: the between-seed variance of a seed's rate difference (paired) or of one
    controller's seed rates (unpaired: both controllers have it); ``var_episode``: the
    between-episode variance of the per-episode difference; ``var_binomial``: the cell variance
    of the difference (two controllers' binomial variances, ``p_a (1 - p_a) + p_b (1 - p_b)``).
    With ``S = n_seeds`` seeds per controller and ``N = n_episodes``,

        V = k var_seed / S + var_episode / N + var_binomial / (S N)   (k = 1 paired, 2 not)
        MDE = (t_{1-alpha/2, df} + t_{power, df}) sqrt(V),  df = min(S, N) - 1

    (the noncentral t replaced by a shifted central one). NaN below 2 seeds or 2 episodes, or
    where ``V`` is 0 (nothing varies: a ceiling, not power).
    """
    if n_seeds < 2 or n_episodes < 2:
        return math.nan
    k = 1 if paired else 2
    v = k * var_seed / n_seeds + var_episode / n_episodes + var_binomial / (n_seeds * n_episodes)
    if not v > 0:
        return math.nan
    ta, tb = t_quantiles(alpha, power, min(n_seeds, n_episodes) - 1)
    return float((ta + tb) * math.sqrt(v))
