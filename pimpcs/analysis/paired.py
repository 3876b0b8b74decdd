"""Comparisons of two controllers scored on the same test episodes.

Every run of a sweep logs ``outcomes.json`` (:func:`pimpcs.evaluation.benchmark.episode_outcomes`):
per scenario the success and safe outcome of each test episode, in episode order, and the
episodes' key. The test episodes are drawn from the scenario and split seeds only, so the runs
of one sweep, whatever their controller or seed, meet the same episodes; the key checks it, and
runs whose keys differ are not paired (:class:`EpisodeMismatch`).

The question a comparison answers is about the training *recipe* (does loss term X help?) on
the *distribution* of episodes, so both the training seeds and the test episodes are samples:

- Rates (success, safe; :func:`binary`, the default): the per-(seed, episode) outcomes of the
  two controllers as (seeds, episodes) tables per scenario, and the test of
  :mod:`pimpcs.analysis.inference` with seeds and episodes random (crossed: the method of
  moments of the two-way design, t on min(seeds, episodes) - 1 degrees of freedom; episodes
  nested in the seeds where each seed met its own): effect, CI, two-sided p, the design's MDE
  (``at_ceiling`` where both controllers are at the same bound in every scenario). Beside it,
  ``p_episodes``: the exact McNemar test on the discordant episodes pooled over seeds; it holds
  the trained networks fixed, one lucky seed can make it tiny, and it is never the verdict.
- :func:`paired_binary`: the former test, a paired t over the seeds' differences in rate, which
  holds the episodes fixed (one extra landing per seed on each of 10 seeds: p ~ 1e-143); kept
  for comparison, not used by the report.
- Continuous metrics (tracking error, landing time; :func:`paired_seeds`): a paired t test over
  seeds of the per-run values (their per-episode values are not logged: the episodes fixed).
- Runs without ``outcomes.json``: the unpaired Welch test over seeds (:func:`welch`).
- Holm's correction over all the comparisons of one report (:func:`holm`, :func:`with_holm`,
  the family named).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy import stats

from pimpcs.analysis import inference
from pimpcs.analysis.outcome_tables import EpisodeMismatch  # runs whose episodes cannot be paired

ALPHA, POWER = 0.05, 0.8
OUTCOMES = "outcomes.json"  # the run artifact
BINARY = {"success_rate": "success", "safe_rate": "safe"}  # metric -> outcomes.json field
SEEDS_EPISODES = "paired t (seeds, same episodes)"  # rates, the former test (paired_binary)
RANDOM = "seeds and episodes random"  # rates, the default (binary): the test column's prefix
SEEDS = "paired t (seeds)"  # continuous metrics: per-run values
WELCH = "Welch (unpaired)"


@dataclass(frozen=True)
class Comparison:
    """Treatment minus control on one metric (``test`` says how it was tested); ``effect``,
    ``ci``, ``p``, ``mde`` and ``p_holm`` are the verdict's test's (``test`` names it)."""

    metric: str
    treatment: str
    control: str
    test: str  # RANDOM (with the design), SEEDS_EPISODES, SEEDS or WELCH
    effect: float  # mean over seeds of the difference (treatment - control)
    ci: tuple[float, float]  # its 95% CI
    p: float  # two-sided, uncorrected
    mde: float  # the smallest |effect| detected at ALPHA with power POWER
    n_pairs: int  # paired episodes over all seeds (0 where not paired by episode)
    n_seeds: int
    n10: int = 0  # episodes only the treatment succeeds on (over all seeds)
    n01: int = 0  # episodes only the control succeeds on
    p_episodes: float = math.nan  # pooled exact McNemar: do *these* networks differ? not a verdict
    p_holm: float = math.nan
    note: str = ""  # why the comparison is not paired, if it is not
    at_ceiling: bool = False  # both at the same bound (all 1 or all 0): no MDE, "at the ceiling"
    df: float = math.nan  # degrees of freedom of the t reference
    family: str = ""  # the Holm family p_holm was corrected in


def random_effects(c: Comparison) -> bool:
    """Whether ``c`` was tested with seeds and episodes random (:func:`binary`)."""
    return c.test.startswith(RANDOM)


def ci95(x: np.ndarray) -> tuple[float, float]:
    """Mean and half-width of the 95% t confidence interval (NaN-free values only)."""
    x = np.asarray(x, float)
    x = x[~np.isnan(x)]
    if len(x) == 0:
        return math.nan, math.nan
    if len(x) == 1:
        return float(x[0]), math.nan
    return float(x.mean()), float(
        stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    )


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


def mde(sd: float, k: int, alpha: float = ALPHA, power: float = POWER) -> float:
    """Minimum detectable mean difference of a two-sided paired t test on ``k`` seeds whose
    differences spread ``sd``:

        MDE = (t_{1-alpha/2, k-1} + t_{power, k-1}) * sd / sqrt(k)

    (the usual approximation: the noncentral t replaced by a shifted central one). NaN below 2
    seeds. At the nominal alpha: Holm's first step tests at alpha / m, so the report's corrected
    MDE is larger.
    """
    if k < 2 or math.isnan(sd):
        return math.nan
    return float((stats.t.ppf(1 - alpha / 2, k - 1) + stats.t.ppf(power, k - 1)) * sd / k**0.5)


def holm(p: list[float]) -> list[float]:
    """Holm's step-down adjusted p-values (``statsmodels`` ``multipletests``); NaN stays NaN and
    is not counted in the family."""
    # statsmodels is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    from statsmodels.stats.multitest import multipletests

    p = np.asarray(p, float)
    out = np.full(len(p), math.nan)
    ok = ~np.isnan(p)
    if ok.any():
        out[ok] = multipletests(p[ok], method="holm")[1]
    return out.tolist()


def with_holm(comps: list[Comparison], family: str = "") -> list[Comparison]:
    """The comparisons with ``p_holm`` set, Holm over all of them (one family, named
    ``family``)."""
    qs = holm([c.p for c in comps])
    return [replace(c, p_holm=q, family=family) for c, q in zip(comps, qs)]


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
    """Mean of ``d``, its 95% t half-width and the paired t p-value (NaN below 2 values; equal
    differences, sd 0: p is the limit, 0, or 1 where they are all 0)."""
    d = d[~np.isnan(d)]
    if len(d) < 2:
        return (float(d.mean()) if len(d) else math.nan), math.nan, math.nan
    sd = d.std(ddof=1)
    if sd == 0:
        return float(d.mean()), 0.0, (1.0 if d.mean() == 0 else 0.0)
    res = stats.ttest_1samp(d, 0.0)
    return float(d.mean()), ci95(d)[1], float(res.pvalue)


def _seed_test(d: np.ndarray, test: str, names: dict, **kw) -> Comparison:
    """The paired t test over seeds of the per-seed differences ``d`` (NaN left out)."""
    d = np.asarray(d, float)
    d = d[~np.isnan(d)]
    m, h, p = _paired_t(d)
    sd = float(d.std(ddof=1)) if len(d) > 1 else math.nan
    return Comparison(
        test=test, effect=m, ci=(m - h, m + h), p=p, mde=mde(sd, len(d)), n_seeds=len(d),
        **names, **kw,
    )  # fmt: skip


def paired_binary(
    pairs: list[tuple[np.ndarray, np.ndarray]],
    metric: str = "",
    treatment: str = "",
    control: str = "",
) -> Comparison:
    """Rates: the paired t test over seeds of the per-seed differences in rate on the same
    episodes (the verdict's test); ``pairs``: per seed the treatment's and control's outcomes
    (bool) on the same episodes. ``p_episodes``: the exact McNemar test on the discordant
    episodes pooled over seeds (these networks, not the recipe)."""
    counts = [discordant(a, b) for a, b in pairs]
    d = np.array([(c10 - c01) / len(a) for (c10, c01), (a, _) in zip(counts, pairs)])
    n10, n01 = sum(c[0] for c in counts), sum(c[1] for c in counts)
    return _seed_test(
        d, SEEDS_EPISODES, {"metric": metric, "treatment": treatment, "control": control},
        n_pairs=sum(len(a) for a, _ in pairs), n10=n10, n01=n01, p_episodes=mcnemar_p(n10, n01),
    )  # fmt: skip


def binary(
    a: list[np.ndarray],
    b: list[np.ndarray],
    paired_seeds: bool = True,
    shared_episodes: bool = True,
    metric: str = "",
    treatment: str = "",
    control: str = "",
) -> Comparison:
    """Rates, the report's test: treatment ``a`` minus control ``b`` with seeds and episodes
    random (:func:`pimpcs.analysis.inference.compare`; per scenario a (seeds, episodes) 0/1
    table, the scenarios weighted alike as the ``suite_`` means are). With paired seeds,
    McNemar's ``p_episodes`` on the discordant (seed, episode) cells beside it."""
    r = inference.compare(a, b, paired_seeds=paired_seeds, shared_episodes=shared_episodes)
    n10 = n01 = 0
    if paired_seeds:
        n10 = int(sum(((x == 1) & (y == 0)).sum() for x, y in zip(a, b)))
        n01 = int(sum(((x == 0) & (y == 1)).sum() for x, y in zip(a, b)))
    return Comparison(
        metric, treatment, control, f"{RANDOM} ({r.method})", r.estimate, (r.ci_low, r.ci_high),
        r.p, r.mde, r.n_seeds * r.n_episodes if paired_seeds else 0,
        min(r.n_seeds, r.n_seeds_control), n10, n01,
        mcnemar_p(n10, n01) if paired_seeds else math.nan, note="" if r.at_ceiling else r.note,
        at_ceiling=r.at_ceiling, df=r.df,
    )  # fmt: skip


def paired_seeds(
    a: np.ndarray, b: np.ndarray, metric: str = "", treatment: str = "", control: str = ""
) -> Comparison:
    """Paired t test over seeds of the per-run values ``a[i] - b[i]`` (seed ``i`` of each);
    seeds where either value is NaN (e.g. no successful episode) are left out."""
    d = np.asarray(a, float) - np.asarray(b, float)
    names = {"metric": metric, "treatment": treatment, "control": control}
    return _seed_test(d, SEEDS, names, n_pairs=0)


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
        metric, treatment, control, WELCH, d, (d - half, d + half), p, m, 0,
        min(len(a), len(b)), note=note,
    )  # fmt: skip
