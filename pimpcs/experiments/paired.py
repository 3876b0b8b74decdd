"""Paired comparisons of two controllers scored on the same test episodes.

Every run of a sweep logs ``outcomes.json`` (:func:`pimpcs.evaluation.benchmark.episode_outcomes`):
per scenario the success and safe outcome of each test episode, in episode order, and the
episodes' key. The test episodes are drawn from the scenario and split seeds only, so the runs
of one sweep, whatever their controller or seed, meet the same episodes; the key checks it, and
runs whose keys differ are not paired (:class:`EpisodeMismatch`).

- Rates (success, safe): per seed the discordant episodes ``n10`` (treatment succeeds, control
  fails) and ``n01`` (the reverse), pooled over seeds into one exact McNemar test (binomial
  test of ``n10`` out of ``n10 + n01`` at 1/2), the paired effect ``(n10 - n01) / N`` over the
  ``N`` paired episodes, its 95% CI by a bootstrap of episodes within each seed, and the
  design's minimum detectable effect (:func:`mde`). McNemar is conditional on the trained
  networks: it asks whether *these* networks differ on the episode distribution, and pools the
  seeds as strata. ``p_seeds``, a paired t test over seeds of the per-seed differences, is the
  check that the difference holds across training seeds (it carries the seed-to-seed spread).
- Continuous metrics (tracking error, landing time): a paired t test over seeds of the per-run
  values (Wilcoxon's exact test cannot go below p = 0.0625 with 5 seeds).
- Holm's correction over all the comparisons of one report (:func:`holm`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy import stats

ALPHA, POWER = 0.05, 0.8
OUTCOMES = "outcomes.json"  # the run artifact
BINARY = {"success_rate": "success", "safe_rate": "safe"}  # metric -> outcomes.json field


class EpisodeMismatch(ValueError):
    """Two runs did not meet the same episodes: their outcomes cannot be paired."""


@dataclass(frozen=True)
class Comparison:
    """Treatment minus control on one metric (``test`` says how it was tested)."""

    metric: str
    treatment: str
    control: str
    test: str  # "McNemar exact", "paired t (seeds)" or "Welch (unpaired)"
    effect: float  # difference (treatment - control) of the means / rates
    ci: tuple[float, float]  # its 95% CI
    p: float  # two-sided, uncorrected
    mde: float  # the smallest |effect| detected at ALPHA with power POWER
    n_pairs: int  # paired episodes over all seeds (0 where not paired by episode)
    n_seeds: int
    n10: int = 0
    n01: int = 0
    p_seeds: float = math.nan  # paired t over seeds of the per-seed differences
    p_holm: float = math.nan
    note: str = ""  # why the comparison is not paired, if it is not


def discordant(a: np.ndarray, b: np.ndarray) -> tuple[int, int]:
    """``(n10, n01)``: episodes where only ``a`` succeeds, and where only ``b`` does."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise EpisodeMismatch(f"{a.shape[0]} episodes against {b.shape[0]}")
    return int((a & ~b).sum()), int((~a & b).sum())


def mcnemar_p(n10: int, n01: int) -> float:
    """Exact two-sided McNemar p-value: binomial test of ``n10`` of ``n10 + n01`` at 1/2."""
    n = n10 + n01
    return 1.0 if n == 0 else float(stats.binomtest(n10, n, 0.5).pvalue)


def mde(discordance: float, n_pairs: int, alpha: float = ALPHA, power: float = POWER) -> float:
    """Minimum detectable paired difference of McNemar's test on ``n_pairs`` pairs:

        MDE = (z_{1-alpha/2} + z_{power}) * sqrt(psi / N)

    with ``psi`` the discordance rate (share of discordant pairs) and ``N = n_pairs``: Connor's
    (1987) normal approximation ``N = (z_{1-alpha/2} sqrt(psi) + z_power sqrt(psi - d^2))^2 /
    d^2`` solved for ``d`` with ``psi - d^2 ~ psi`` (slightly conservative). NaN where no pair is
    discordant (the discordance rate is then unknown). At the nominal alpha: Holm's first step
    tests at alpha / m, so the report's corrected MDE is larger.
    """
    if n_pairs <= 0 or discordance <= 0:
        return math.nan
    z = stats.norm.ppf(1 - alpha / 2) + stats.norm.ppf(power)
    return float(z * math.sqrt(discordance / n_pairs))


def holm(p: list[float]) -> list[float]:
    """Holm's step-down adjusted p-values (``statsmodels`` ``multipletests``); NaN stays NaN and
    is not counted in the family."""
    from statsmodels.stats.multitest import multipletests

    p = np.asarray(p, float)
    out = np.full(len(p), math.nan)
    ok = ~np.isnan(p)
    if ok.any():
        out[ok] = multipletests(p[ok], method="holm")[1]
    return out.tolist()


def with_holm(comps: list[Comparison]) -> list[Comparison]:
    """The comparisons with ``p_holm`` set, Holm over all of them (one family)."""
    return [replace(c, p_holm=q) for c, q in zip(comps, holm([c.p for c in comps]))]


def pair_outcomes(a: dict, b: dict, scenarios: list[str], field: str) -> tuple[np.ndarray, ...]:
    """The ``field`` outcomes (``success`` or ``safe``) of two runs' ``outcomes.json`` on
    ``scenarios``, concatenated in episode order; EpisodeMismatch where a scenario is missing
    from one or the two runs met different episodes there (different keys)."""
    xa, xb = [], []
    for sc in scenarios:
        oa, ob = a["scenarios"].get(sc), b["scenarios"].get(sc)
        if oa is None or ob is None:
            raise EpisodeMismatch(f"scenario {sc} is missing from one run's outcomes")
        if oa["key"] != ob["key"] or len(oa[field]) != len(ob[field]):
            raise EpisodeMismatch(f"scenario {sc}: the runs met different episodes")
        xa.append(oa[field])
        xb.append(ob[field])
    return np.concatenate(xa).astype(bool), np.concatenate(xb).astype(bool)


def _paired_t(d: np.ndarray) -> tuple[float, float, float]:
    """Mean of ``d``, its 95% t half-width and the paired t p-value (NaN below 2 values)."""
    d = d[~np.isnan(d)]
    if len(d) < 2:
        return (float(d.mean()) if len(d) else math.nan), math.nan, math.nan
    sd = d.std(ddof=1)
    if sd == 0:
        return float(d.mean()), 0.0, (1.0 if d.mean() == 0 else 0.0)
    res = stats.ttest_1samp(d, 0.0)
    half = stats.t.ppf(0.975, len(d) - 1) * sd / math.sqrt(len(d))
    return float(d.mean()), float(half), float(res.pvalue)


def paired_binary(
    pairs: list[tuple[np.ndarray, np.ndarray]],
    metric: str = "",
    treatment: str = "",
    control: str = "",
    n_boot: int = 4000,
    seed: int = 0,
) -> Comparison:
    """Exact McNemar on the discordant episodes pooled over seeds; ``pairs``: per seed the
    treatment's and control's outcomes (bool) on the same episodes.

    The CI resamples episodes with replacement within each seed (a seed's discordant counts
    are multinomial over +1, -1 and 0), percentile interval of ``n_boot`` draws.
    """
    counts = [discordant(a, b) for a, b in pairs]
    sizes = np.array([len(a) for a, _ in pairs])
    n10, n01 = sum(c[0] for c in counts), sum(c[1] for c in counts)
    N = int(sizes.sum())
    effect = (n10 - n01) / N
    rng = np.random.default_rng(seed)
    boot = np.zeros(n_boot)
    for (c10, c01), n in zip(counts, sizes):
        draws = rng.multinomial(n, [c10 / n, c01 / n, 1 - (c10 + c01) / n], size=n_boot)
        boot += draws[:, 0] - draws[:, 1]
    lo, hi = np.percentile(boot / N, [2.5, 97.5])
    per_seed = np.array([(c10 - c01) / n for (c10, c01), n in zip(counts, sizes)])
    return Comparison(
        metric,
        treatment,
        control,
        "McNemar exact",
        float(effect),
        (float(lo), float(hi)),
        mcnemar_p(n10, n01),
        mde((n10 + n01) / N, N),
        N,
        len(pairs),
        n10,
        n01,
        p_seeds=_paired_t(per_seed)[2],
    )


def _t_mde(sd: float, k: int, alpha: float = ALPHA, power: float = POWER) -> float:
    """Smallest mean difference a two-sided t test on ``k`` values of spread ``sd`` detects:
    ``(t_{1-alpha/2, k-1} + t_{power, k-1}) * sd / sqrt(k)`` (NaN below 2 values)."""
    if k < 2 or math.isnan(sd):
        return math.nan
    return float((stats.t.ppf(1 - alpha / 2, k - 1) + stats.t.ppf(power, k - 1)) * sd / k**0.5)


def paired_seeds(
    a: np.ndarray, b: np.ndarray, metric: str = "", treatment: str = "", control: str = ""
) -> Comparison:
    """Paired t test over seeds of the per-run values ``a[i] - b[i]`` (seed ``i`` of each);
    seeds where either value is NaN (e.g. no successful episode) are left out."""
    d = np.asarray(a, float) - np.asarray(b, float)
    d = d[~np.isnan(d)]
    m, h, p = _paired_t(d)
    sd = float(d.std(ddof=1)) if len(d) > 1 else math.nan
    return Comparison(
        metric, treatment, control, "paired t (seeds)", m, (m - h, m + h), p,
        _t_mde(sd, len(d)), 0, len(d), p_seeds=p,
    )  # fmt: skip


def welch(
    a: np.ndarray, b: np.ndarray, metric: str = "", treatment: str = "", control: str = "",
    note: str = "",
) -> Comparison:  # fmt: skip
    """Unpaired Welch test of the means over seeds (runs without outcomes to pair); its MDE
    ``(z_{1-alpha/2} + z_power) * se`` with the Welch standard error."""
    a, b = a[~np.isnan(a)], b[~np.isnan(b)]
    d = float(a.mean() - b.mean()) if len(a) and len(b) else math.nan
    p, half, m = math.nan, math.nan, math.nan
    if len(a) >= 2 and len(b) >= 2:
        va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
        se = math.sqrt(va + vb)
        if se == 0:
            p, half = (1.0 if d == 0 else 0.0), 0.0
        else:
            dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
            half = float(stats.t.ppf(0.975, dof) * se)
            p = float(2 * stats.t.sf(abs(d) / se, dof))
        m = float((stats.norm.ppf(1 - ALPHA / 2) + stats.norm.ppf(POWER)) * se)
    return Comparison(
        metric, treatment, control, "Welch (unpaired)", d, (d - half, d + half), p, m, 0,
        min(len(a), len(b)), note=note,
    )  # fmt: skip
