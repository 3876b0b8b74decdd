"""Inference on success rates with both the training seeds and the test episodes random.

The design of the ablation: every controller is trained with ``S`` seeds and each trained
network is scored on the same ``N`` test episodes per scenario, a binary outcome per (seed,
episode). A claim about a loss term is about the training *recipe* on the *distribution* of
episodes, so both the seeds and the episodes are samples, crossed (every seed meets every
episode). The paired t test over seed means treats the episodes as fixed: ten seeds that each
land one extra episode give every seed the difference 0.01, a seed-level standard deviation of
0 and p ~ 1e-143, whereas 10 extra landings in 1,000 outcomes say little about new episodes.

Model (one scenario; :func:`compare` also takes several, episodes nested in scenarios). For the
paired design (controller ``a``'s seed ``s`` beside ``b``'s seed ``s``, the same episodes) the
per-cell difference ``D[s, e] = Y_a[s, e] - Y_b[s, e]`` in {-1, 0, 1} is

    D[s, e] = delta + alpha_s + beta_e + eps[s, e]

with a seed effect (variance ``sigma_s^2``), an episode effect (``sigma_e^2``: the treatment
helps on some episodes and not others) and a seed x episode term carrying the binomial noise
(``sigma_c^2``), all random and independent. The estimate is the mean difference in success
rate, ``delta_hat = mean(D)``, and

    Var(delta_hat) = sigma_s^2 / S + sigma_e^2 / N + sigma_c^2 / (S N).

The components are estimated by the method of moments of the two-way table without
replication (the ANOVA estimators: mean squares of the seed means, of the episode means and of
the interaction residual), each truncated at 0, so the plug-in variance is never below the
binomial term's own estimate ``MS_res / (S N)``. The test is Wald's, ``t = delta_hat / se``,
referred to a t distribution on ``min(S, N) - 1`` degrees of freedom: the smaller of the two
random samples bounds what the data can say, the reference a Satterthwaite combination of the
two mean squares can never fall below. Truncating the components and the small reference make
the test conservative; ``tests/test_inference.py`` simulates crossed binary designs under the
null (seed and episode random effects, controller-specific episode effects) and finds the
false-positive rate at 0.05 below it.

Why this and not the alternatives of the statistics notes:

- The *pigeonhole bootstrap* (Owen, 2007, Ann. Appl. Stat. 1(2), 386-411: resample seeds and
  episodes independently with replacement, keep every crossed cell) targets the same variance
  and is mildly conservative: the seed means and the episode means it resamples each carry the
  interaction once more, so its expectation holds about ``3 sigma_c^2 / (S N)`` where the
  variance has one. It needs thousands of resamples per comparison (a simulation of the test's
  false-positive rate, thousands of those). It is here
  (:func:`~pimpcs.analysis.bootstrap.pigeonhole`, ``method=PIGEONHOLE``) as the check of the
  closed form: its variance is computed exactly in ``tests/test_inference.py`` and lies
  between the moment estimate and three times it.
- A crossed random-effects logistic model (statsmodels ``BinomialBayesMixedGLM``) is a
  variational Bayes fit whose posterior is not a calibrated frequentist test and breaks down at
  rates near 0 and 1, where the ablation's scenarios mostly are; a linear mixed model on the
  0/1 outcomes with crossed variance components is, for the balanced design, this moment
  estimator fitted by REML, slower and with boundary problems of its own.

Other designs (:func:`compare`): *unpaired seeds* (the two controllers' seeds are different
draws: the seed terms of each controller add, the episodes still pair the two), and *episodes
not shared* (each seed met its own episodes, e.g. drawn from its own seed: the episodes are
nested in the seeds, the seed means carry all the variance, and the test is the one over seed
means, on ``S - 1`` degrees of freedom, Welch's where the seeds are unpaired).

Exact cases: the estimate's numerator is an integer (sums of 0/1 outcomes), so identical
outcomes give exactly 0 and p = 1, never a t statistic of rounding noise; a table whose
differences are constant within every scenario has no estimable variance and uses the binomial
variance of the smoothed rates (Jeffreys, ``(x + 1/2) / (n + 1)``) instead of 0.

Power (:func:`~pimpcs.analysis.power.mde`): the smallest difference the design detects
two-sided at ``alpha`` with power ``power``, ``(t_{1-alpha/2, df} + t_{power, df}) * sqrt(V)``
with ``V`` built from the design's variance components: the estimated between-seed and
between-episode components, and as the seed x episode term the binomial variance
``p_a (1 - p_a) + p_b (1 - p_b)`` of the two controllers' (smoothed) rates, an upper bound of
the cell variance (so the MDE does not shrink because one comparison's outcomes happen to
agree). Where both controllers are at the same
bound (all 1.00 or all 0.00) in every scenario the comparison is *at the ceiling*: nothing
about power can be said from those outcomes, ``mde`` is NaN and :func:`verdict` says so.

Multiplicity: :func:`holm`, Holm's step-down over every result of one report (statsmodels
``multipletests``), the family named on each result.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from fractions import Fraction

import numpy as np
from scipy import stats

from pimpcs.analysis.bootstrap import pigeonhole
from pimpcs.analysis.moments import (
    Parts,
    Table,
    as_tables,
    at_same_bound,
    components,
    constant,
    exact_difference,
    exact_weights,
    jeffreys_var,
    resid_ms,
    sample_var,
    seed_term,
    weights,
)
from pimpcs.analysis.power import ALPHA, POWER, t_quantiles

MOMENTS = "crossed seeds x episodes, moments, t"  # the default (closed form)
PIGEONHOLE = "crossed seeds x episodes, pigeonhole bootstrap"
NESTED = "episodes nested in seeds, t over seeds"
CEILING = "at the ceiling"


@dataclass(frozen=True)
class Inference:
    """Treatment minus control in success rate (a difference of proportions in [-1, 1])."""

    estimate: float
    ci_low: float  # two-sided 1 - alpha interval
    ci_high: float
    p: float  # two-sided, uncorrected
    mde: float  # smallest |difference| detected at alpha with power; NaN at the ceiling
    method: str  # MOMENTS, PIGEONHOLE or NESTED, with "paired seeds" / "unpaired seeds"
    at_ceiling: bool  # both controllers at the same bound (all 1 or all 0) in every scenario
    n_seeds: int  # the treatment's seeds (the control's: n_seeds_control)
    n_episodes: int  # episodes per seed, all scenarios together
    n_seeds_control: int = 0
    n_scenarios: int = 1
    se: float = math.nan  # the standard error the test and the interval use
    df: float = math.nan  # degrees of freedom of the t reference
    var_seed: float = math.nan  # the variance of the estimate from the seeds ...
    var_episode: float = math.nan  # ... from the episodes ...
    var_cell: float = math.nan  # ... and from the seed x episode (binomial) term
    alpha: float = ALPHA
    power: float = POWER
    p_holm: float = math.nan
    family: str = ""  # the Holm family this result was corrected in
    note: str = ""


def _check_design(
    a: list[np.ndarray], b: list[np.ndarray], paired_seeds: bool, shared_episodes: bool
) -> tuple[int, int]:
    """The two controllers' seeds (rows), after checking that the tables fit the design."""
    if len(a) != len(b) or not a:
        raise ValueError("a and b need the same scenarios")
    for x, y in zip(a, b):
        if shared_episodes and x.shape[1] != y.shape[1]:
            raise ValueError("shared episodes: the same number per scenario in a and b")
        if x.shape[0] != a[0].shape[0] or y.shape[0] != b[0].shape[0]:
            raise ValueError("every scenario needs the same seeds (rows)")
    sa, sb = a[0].shape[0], b[0].shape[0]
    if paired_seeds and sa != sb:
        raise ValueError(f"paired seeds: {sa} rows against {sb}")
    return sa, sb


def _base_method(method: str, shared_episodes: bool) -> str:
    """The test's name before its seed design: NESTED, else ``method`` (MOMENTS, PIGEONHOLE)."""
    if not shared_episodes:
        return NESTED
    if method not in (MOMENTS, PIGEONHOLE):
        raise ValueError(f"method must be MOMENTS or PIGEONHOLE, got {method!r}")
    return method


def _degrees_of_freedom(
    a: list[np.ndarray], b: list[np.ndarray], w: np.ndarray, paired_seeds: bool,
    shared_episodes: bool,
) -> float:  # fmt: skip
    """The t reference's degrees of freedom: ``min(S, N) - 1`` for shared episodes, else over
    the seeds (``S - 1`` paired, Welch's for unpaired seeds, never below ``min(S) - 1``)."""
    sa, sb = a[0].shape[0], b[0].shape[0]
    s_min = min(sa, sb)
    if shared_episodes:
        return float(min(s_min, sum(t.shape[1] for t in a)) - 1)
    if paired_seeds:
        return float(sa - 1)
    va = seed_term(a, w, True)[0]  # Welch over the two seed samples
    vb = seed_term(b, w, True)[0]
    df = (va + vb) ** 2 / (va**2 / (sa - 1) + vb**2 / (sb - 1)) if va + vb > 0 else sa - 1.0
    return float(max(df, s_min - 1))


def _variance_parts(parts: Parts) -> tuple[float, float, float, list[str]]:
    """``(seed, episode, cell, notes)``: the estimate's variance in the parts the test uses
    (the smoothed binomial variance alone where the table is degenerate, said in a note)."""
    if parts.degenerate:
        note = (
            "the differences are constant within every scenario: the smoothed binomial "
            "variance stands in for the seed and episode variance"
        )
        return 0.0, 0.0, parts.cell_binomial, [note]
    return parts.seed, parts.episode, parts.cell, []


def _design_variance(parts: Parts, shared_episodes: bool) -> float:
    """The variance of the design's power: the seed and episode components as estimated, the
    cell term the binomial variance of the two rates (an upper bound; nested: the larger of
    it and the observed within-seed variance, which holds the episodes too)."""
    if parts.degenerate:
        return parts.cell_binomial
    cell = max(parts.cell, parts.cell_binomial) if not shared_episodes else parts.cell_binomial
    return parts.seed + parts.episode + cell


def compare(
    a: Table,
    b: Table,
    paired_seeds: bool = True,
    shared_episodes: bool = True,
    weight: str = "scenario",
    alpha: float = ALPHA,
    power: float = POWER,
    method: str = MOMENTS,
    n_boot: int = 2000,
    rng: int | np.random.Generator = 0,
) -> Inference:
    """Treatment ``a`` minus control ``b`` in success rate, seeds and episodes random.

    ``a``, ``b``: per scenario a (seeds, episodes) 0/1 table (one array, a list, or a dict by
    scenario name), episode ``j`` of a scenario the same episode in both where
    ``shared_episodes`` (else: each seed's own episodes, the same for the two controllers' seed
    ``s`` where ``paired_seeds``). ``paired_seeds``: row ``s`` of ``a`` and of ``b`` share the
    seed (same row count needed); else the seeds are independent draws. ``weight``:
    ``"scenario"`` (each scenario alike: the report's ``suite_`` means) or ``"episode"`` (all
    episodes pooled). ``method``: :data:`MOMENTS` (default; closed form, module docstring) or
    :data:`PIGEONHOLE` (the bootstrap's standard error, same t reference).
    """
    a, b = as_tables(a), as_tables(b)
    sa, sb = _check_design(a, b, paired_seeds, shared_episodes)
    w = weights(a, weight)
    n_ep = sum(t.shape[1] for t in a)
    est_exact = exact_difference(a, b, weight)
    est = float(est_exact)
    at_ceiling = all(at_same_bound(a, b))
    design = "paired seeds" if paired_seeds else "unpaired seeds"
    base = _base_method(method, shared_episodes)
    common = {
        "n_seeds": sa, "n_episodes": n_ep, "n_seeds_control": sb, "n_scenarios": len(a),
        "at_ceiling": at_ceiling, "method": f"{base}, {design}", "alpha": alpha, "power": power,
    }  # fmt: skip
    s_min = min(sa, sb)
    if s_min < 2 or min(t.shape[1] for t in a) < 2:
        note = "one seed: the between-seed variance is not estimable" if s_min < 2 else ""
        return Inference(
            est, math.nan, math.nan, math.nan, math.nan,
            note=note or "one episode per scenario", **common,
        )  # fmt: skip
    parts = components(a, b, w, paired_seeds, shared_episodes)
    df = _degrees_of_freedom(a, b, w, paired_seeds, shared_episodes)
    vs, ve, vc, notes = _variance_parts(parts)
    var = vs + ve + vc
    if method == PIGEONHOLE and shared_episodes and not parts.degenerate:
        var = float(np.var(pigeonhole(a, b, paired_seeds, weight, n_boot, rng), ddof=1))
    se = math.sqrt(var)
    ta, tb = t_quantiles(alpha, power, df)
    # identical or balanced outcomes: t = 0 exactly, p = 1 without a t path for rounding
    p = 1.0 if est_exact == 0 else float(2 * stats.t.sf(abs(est) / se, df))
    if at_ceiling:
        m = math.nan
        notes.append(f"{CEILING}: both controllers at the same bound in every scenario")
    else:  # the design's power (_design_variance)
        m = float((ta + tb) * math.sqrt(_design_variance(parts, shared_episodes)))
    return Inference(
        est, est - ta * se, est + ta * se, p, m, se=se, df=df, var_seed=float(vs),
        var_episode=float(ve), var_cell=float(vc), note="; ".join(notes), **common,
    )  # fmt: skip


@dataclass(frozen=True)
class Rate:
    """One controller's success rate over its seeds and the episodes, both random."""

    estimate: float
    ci_low: float  # two-sided 1 - alpha interval, clipped to [0, 1]
    ci_high: float
    se: float
    df: float
    n_seeds: int
    n_episodes: int  # per seed, all scenarios together
    method: str
    note: str = ""


def rate(
    a: Table, shared_episodes: bool = True, weight: str = "scenario", alpha: float = ALPHA
) -> Rate:
    """The (weighted) success rate of one controller's (seeds, episodes) tables and its
    interval with seeds and episodes random: the same moments as :func:`compare` on one table,
    ``Var = max(0, var(seed rates) - Q) / S + sum_k w_k^2 max(0, var(episode rates) -
    MS_res / S) / N_k + Q / S`` (``Q = sum_k w_k^2 MS_res,k / N_k``), t on ``min(S, N) - 1``
    degrees of freedom (``shared_episodes=False``: the seed rates alone, ``S - 1``); tables
    constant within every scenario (e.g. all 1.00) use the smoothed binomial variance."""
    a = as_tables(a)
    w = weights(a, weight)
    s, n_ep = a[0].shape[0], sum(t.shape[1] for t in a)
    est = float(
        sum(wk * Fraction(int(t.sum()), t.size) for wk, t in zip(exact_weights(a, weight), a))
    )
    method = MOMENTS if shared_episodes else NESTED
    if s < 2 or min(t.shape[1] for t in a) < 2:
        return Rate(est, math.nan, math.nan, math.nan, math.nan, s, n_ep, method, "one seed")
    note = ""
    if all(constant(t) for t in a):
        var = sum(wk**2 * jeffreys_var(t) / t.size for wk, t in zip(w, a))
        note = "constant outcomes: the smoothed binomial variance"
    else:
        vs, qs = seed_term(a, w, nested=not shared_episodes)
        var = max(0.0, vs - qs) + qs
        if shared_episodes:
            for wk, t in zip(w, a):
                within = resid_ms(t) / s
                var += wk**2 * max(0.0, float(sample_var(t.mean(0))) - within) / t.shape[1]
    df = float(min(s, n_ep) - 1 if shared_episodes else s - 1)
    se = math.sqrt(var)
    h = float(stats.t.ppf(1 - alpha / 2, df)) * se
    return Rate(est, max(0.0, est - h), min(1.0, est + h), se, df, s, n_ep, method, note)


def significant(r: Inference, alpha: float | None = None) -> bool:
    """Significant at ``alpha`` (default the result's), Holm's p where it has one."""
    q = r.p_holm if not math.isnan(r.p_holm) else r.p
    return not math.isnan(q) and q < (r.alpha if alpha is None else alpha)


def verdict(r: Inference) -> str:
    """``at the ceiling``, ``higher`` / ``lower`` (significant, Holm's p where set), ``no
    difference detected`` or ``not testable``."""
    if r.at_ceiling:
        return CEILING
    if math.isnan(r.p):
        return "not testable"
    if significant(r):
        return "higher" if r.estimate > 0 else "lower"
    return "no difference detected"


def holm(results: Sequence[Inference], family: str) -> list[Inference]:
    """``results`` with ``p_holm`` (Holm's step-down, statsmodels ``multipletests``) over all of
    them, one family named ``family``; a result without a p-value (NaN) is not counted."""
    # statsmodels is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    from statsmodels.stats.multitest import multipletests

    p = np.array([r.p for r in results], float)
    q = np.full(len(p), math.nan)
    ok = ~np.isnan(p)
    if ok.any():
        q[ok] = multipletests(p[ok], method="holm")[1]
    return [replace(r, p_holm=float(x), family=family) for r, x in zip(results, q)]
