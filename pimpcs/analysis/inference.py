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
  false-positive rate, thousands of those). It is here (:func:`pigeonhole`,
  ``method=PIGEONHOLE``) as the check of the closed form: its variance is computed exactly in
  ``tests/test_inference.py`` and lies between the moment estimate and three times it.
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

Power (:func:`mde`): the smallest difference the design detects two-sided at ``alpha`` with
power ``power``, ``(t_{1-alpha/2, df} + t_{power, df}) * sqrt(V)`` with ``V`` built from the
design's variance components: the estimated between-seed and between-episode components, and
as the seed x episode term the binomial variance ``p_a (1 - p_a) + p_b (1 - p_b)`` of the two
controllers' (smoothed) rates, an upper bound of the cell variance (so the MDE does not shrink
because one comparison's outcomes happen to agree). Where both controllers are at the same
bound (all 1.00 or all 0.00) in every scenario the comparison is *at the ceiling*: nothing
about power can be said from those outcomes, ``mde`` is NaN and :func:`verdict` says so.

Multiplicity: :func:`holm`, Holm's step-down over every result of one report (statsmodels
``multipletests``), the family named on each result.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from fractions import Fraction

import numpy as np
from scipy import stats

ALPHA, POWER = 0.05, 0.8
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


Table = np.ndarray | Sequence[np.ndarray] | Mapping[str, np.ndarray]


class EpisodeMismatch(ValueError):
    """Runs whose outcomes cannot be laid side by side (different or missing episodes)."""


def outcome_tables(
    runs_a: Sequence[Mapping], runs_b: Sequence[Mapping], scenarios: Sequence[str], field: str,
    paired_seeds: bool = True,
) -> tuple[list[np.ndarray], list[np.ndarray], bool]:  # fmt: skip
    """Two controllers' runs' ``outcomes.json`` (one per seed, in seed order where
    ``paired_seeds``) as per-scenario (seeds, episodes) tables of ``field`` (``success`` or
    ``safe``), and whether the episodes are shared: ``True`` where every run of both met the
    same episodes of a scenario (the same key), ``False`` where each seed met its own (paired
    seeds, the two controllers' seed ``s`` the same key, seeds different keys). Raises
    :class:`EpisodeMismatch` otherwise or where a scenario is missing."""
    ta: list[np.ndarray] = []
    tb: list[np.ndarray] = []
    designs = set()
    for sc in scenarios:
        rows = []
        for side in (runs_a, runs_b):
            got = [r["scenarios"].get(sc) for r in side]
            if any(g is None for g in got):
                raise EpisodeMismatch(f"scenario {sc} is missing from a run's outcomes")
            rows.append(got)
        keys_a, keys_b = [g["key"] for g in rows[0]], [g["key"] for g in rows[1]]
        n = {len(g[field]) for side in rows for g in side}
        if len(n) != 1:
            raise EpisodeMismatch(f"scenario {sc}: the runs met different numbers of episodes")
        if len(set(keys_a) | set(keys_b)) == 1:
            designs.add(True)
        elif paired_seeds and keys_a == keys_b and len(set(keys_a)) == len(keys_a):
            designs.add(False)  # each seed its own episodes, both controllers' seed s alike
        else:
            raise EpisodeMismatch(f"scenario {sc}: the runs met different episodes")
        ta.append(np.array([g[field] for g in rows[0]], np.int64))
        tb.append(np.array([g[field] for g in rows[1]], np.int64))
    if len(designs) > 1:
        raise EpisodeMismatch("some scenarios shared their episodes between seeds, others not")
    return ta, tb, designs != {False}


def _tables(x: Table) -> list[np.ndarray]:
    """One or several (seeds, episodes) 0/1 tables as a list of int arrays."""
    if isinstance(x, Mapping):
        x = list(x.values())
    elif isinstance(x, np.ndarray) and x.ndim == 2:
        x = [x]
    out = []
    for t in x:
        t = np.asarray(t)
        if t.ndim != 2:
            raise ValueError(f"outcomes must be (seeds, episodes) tables, got shape {t.shape}")
        if not np.isin(t, (0, 1)).all():
            raise ValueError("outcomes must be 0/1")
        out.append(t.astype(np.int64))
    return out


def _jeffreys_var(t: np.ndarray) -> float:
    """Binomial variance of a table's rate smoothed to ``(x + 1/2) / (n + 1)``: > 0 always."""
    r = (t.sum() + 0.5) / (t.size + 1)
    return float(r * (1 - r))


def _var(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Sample variance (ddof 1), exactly 0 where the values are equal (no rounding residue)."""
    x = np.asarray(x, float)
    v = np.var(x, axis=axis, ddof=1)
    return np.where((x == np.take(x, [0], axis=axis)).all(axis=axis), 0.0, v)


def _resid_ms(t: np.ndarray) -> float:
    """Interaction (residual) mean square of a two-way table without replication."""
    s, n = t.shape
    if s < 2 or n < 2:
        return math.nan
    r = t - t.mean(1, keepdims=True) - t.mean(0, keepdims=True) + t.mean()
    return float((r**2).sum() / ((s - 1) * (n - 1)))


def _constant(t: np.ndarray) -> bool:
    return bool((t == t.flat[0]).all())


@dataclass(frozen=True)
class _Parts:
    """The estimate's variance in parts: from the seeds, the episodes and the cells (observed,
    truncated moments), and the cell part with the binomial variances of the rates (the MDE's)."""

    seed: float
    episode: float
    cell: float
    cell_binomial: float
    degenerate: bool  # no estimable variance: differences constant within each scenario


def _seed_term(tabs: list[np.ndarray], w: np.ndarray, nested: bool) -> tuple[float, float]:
    """``(var(seed means) / S, Q / S)`` for one controller (or the paired differences): the
    variance of the seeds' weighted rates over ``S``, and the part of it the cells explain
    (the interaction mean squares; nested episodes: the within-seed variances)."""
    s = tabs[0].shape[0]
    y = sum(wk * t.sum(1) / t.shape[1] for wk, t in zip(w, tabs))  # each seed's weighted rate
    vy = float(_var(np.asarray(y, float))) if s > 1 else math.nan
    if nested:  # within a seed, episodes and cells together
        q = sum(wk**2 * float(np.mean(_var(t, 1))) / t.shape[1] for wk, t in zip(w, tabs))
    else:
        q = sum(wk**2 * _resid_ms(t) / t.shape[1] for wk, t in zip(w, tabs))
    return vy / s, q / s


def _components(
    a: list[np.ndarray], b: list[np.ndarray], w: np.ndarray, paired: bool, shared: bool
) -> _Parts:
    """The estimate's variance in seed, episode and cell parts (truncated moments)."""
    if paired:
        d = [x - y for x, y in zip(a, b)]
        degenerate = all(_constant(t) for t in d)
        groups = [d]
    else:
        degenerate = all(_constant(t) for t in a) and all(_constant(t) for t in b)
        groups = [a, b]
    binom = []  # per group: sum_k w_k^2 v_k / (S N_k), v the binomial variance of its cells
    for g in groups:
        s = g[0].shape[0]
        if paired:
            v = [_jeffreys_var(x) + _jeffreys_var(y) for x, y in zip(a, b)]
        else:
            v = [_jeffreys_var(t) for t in g]
        binom.append(sum(wk**2 * vk / (s * t.shape[1]) for wk, vk, t in zip(w, v, g)))
    if degenerate:
        return _Parts(0.0, 0.0, 0.0, float(sum(binom)), True)
    seed = cell = 0.0
    for g in groups:
        vs, qs = _seed_term(g, w, nested=not shared)
        seed += max(0.0, vs - qs)
        cell += qs
    episode = 0.0
    if shared:  # episode means of the difference, within each scenario
        for k, wk in enumerate(w):
            n = a[k].shape[1]
            c = a[k].mean(0) - b[k].mean(0)
            within = sum(_resid_ms(g[k]) / g[k].shape[0] for g in groups)
            episode += wk**2 * max(0.0, float(_var(c)) - within) / n
    return _Parts(seed, episode, cell, float(sum(binom)), False)


def _weights(tabs: list[np.ndarray], weight: str) -> np.ndarray:
    n = np.array([t.shape[1] for t in tabs], float)
    if weight == "scenario":
        return np.full(len(tabs), 1 / len(tabs))
    if weight == "episode":
        return n / n.sum()
    raise ValueError(f"weight must be 'scenario' or 'episode', got {weight!r}")


def _fr_weights(tabs: list[np.ndarray], weight: str) -> list[Fraction]:
    """:func:`_weights` as exact fractions."""
    total = sum(t.shape[1] for t in tabs)
    if weight == "scenario":
        return [Fraction(1, len(tabs))] * len(tabs)
    return [Fraction(t.shape[1], total) for t in tabs]


def _estimate(a: list[np.ndarray], b: list[np.ndarray], weight: str) -> Fraction:
    """The weighted difference in rate, exactly (the outcomes are integers)."""
    return sum(
        (wk * (Fraction(int(x.sum()), x.size) - Fraction(int(y.sum()), y.size))
         for wk, x, y in zip(_fr_weights(a, weight), a, b)),
        Fraction(0),
    )  # fmt: skip


def _tq(alpha: float, power: float, df: float) -> tuple[float, float]:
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
    ta, tb = _tq(alpha, power, min(n_seeds, n_episodes) - 1)
    return float((ta + tb) * math.sqrt(v))


def _ceiling(a: list[np.ndarray], b: list[np.ndarray]) -> list[bool]:
    """Per scenario: both controllers at the same bound (all 1 or all 0)."""
    out = []
    for x, y in zip(a, b):
        v = x.flat[0]
        out.append(bool(_constant(x) and _constant(y) and y.flat[0] == v))
    return out


def pigeonhole(
    a: Table,
    b: Table,
    paired_seeds: bool = True,
    weight: str = "scenario",
    n_boot: int = 2000,
    rng: int | np.random.Generator = 0,
) -> np.ndarray:
    """The pigeonhole bootstrap distribution of the weighted difference in rate (Owen, 2007):
    each replicate draws the seeds (one draw for both controllers where ``paired_seeds``, else
    one per controller) and, independently, each scenario's episodes with replacement, and
    keeps every crossed cell; a seed draw is shared by the scenarios (one network met them all).
    Returns ``n_boot`` replicates (vectorised: resampling counts times the table)."""
    rng = np.random.default_rng(rng)
    a, b = _tables(a), _tables(b)
    w = _weights(a, weight)
    sa, sb = a[0].shape[0], b[0].shape[0]
    ca = rng.multinomial(sa, np.full(sa, 1 / sa), n_boot).astype(float)  # (B, S) seed counts
    cb = ca if paired_seeds else rng.multinomial(sb, np.full(sb, 1 / sb), n_boot).astype(float)
    out = np.zeros(n_boot)
    for wk, x, y in zip(w, a, b):
        n = x.shape[1]
        ce = rng.multinomial(n, np.full(n, 1 / n), n_boot).astype(float)  # (B, N)
        ra = ((ca @ x) * ce).sum(1) / (sa * n)
        rb = ((cb @ y) * ce).sum(1) / (sb * n)
        out += wk * (ra - rb)
    return out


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
    a, b = _tables(a), _tables(b)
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
    w = _weights(a, weight)
    n_ep = sum(t.shape[1] for t in a)
    est_exact = _estimate(a, b, weight)
    est = float(est_exact)
    ceiling = _ceiling(a, b)
    at_ceiling = all(ceiling)
    design = "paired seeds" if paired_seeds else "unpaired seeds"
    if not shared_episodes:
        base = NESTED
    else:
        base = method if method in (MOMENTS, PIGEONHOLE) else None
        if base is None:
            raise ValueError(f"method must be MOMENTS or PIGEONHOLE, got {method!r}")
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
    parts = _components(a, b, w, paired_seeds, shared_episodes)
    if shared_episodes:
        df = float(min(s_min, n_ep) - 1)
    elif paired_seeds:
        df = float(sa - 1)
    else:  # Welch over the two seed samples
        va = _seed_term(a, w, True)[0]
        vb = _seed_term(b, w, True)[0]
        df = (va + vb) ** 2 / (va**2 / (sa - 1) + vb**2 / (sb - 1)) if va + vb > 0 else sa - 1.0
        df = float(max(df, s_min - 1))
    notes = []
    if parts.degenerate:
        vs, ve, vc = 0.0, 0.0, parts.cell_binomial
        notes.append(
            "the differences are constant within every scenario: the smoothed binomial "
            "variance stands in for the seed and episode variance"
        )
    else:
        vs, ve, vc = parts.seed, parts.episode, parts.cell
    var = vs + ve + vc
    if method == PIGEONHOLE and shared_episodes and not parts.degenerate:
        var = float(np.var(pigeonhole(a, b, paired_seeds, weight, n_boot, rng), ddof=1))
    se = math.sqrt(var)
    ta, tb = _tq(alpha, power, df)
    # identical or balanced outcomes: t = 0 exactly, p = 1 without a t path for rounding
    p = 1.0 if est_exact == 0 else float(2 * stats.t.sf(abs(est) / se, df))
    # the design's power: the seed and episode components as estimated, the cell term the
    # binomial variance of the two rates (an upper bound; nested: the larger of it and the
    # observed within-seed variance, which holds the episodes too)
    if at_ceiling:
        m = math.nan
        notes.append(f"{CEILING}: both controllers at the same bound in every scenario")
    else:
        v_design = parts.cell_binomial
        if not parts.degenerate:
            cell = max(parts.cell, parts.cell_binomial) if not shared_episodes else v_design
            v_design = parts.seed + parts.episode + cell
        m = float((ta + tb) * math.sqrt(v_design))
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
    a = _tables(a)
    w = _weights(a, weight)
    s, n_ep = a[0].shape[0], sum(t.shape[1] for t in a)
    est = float(
        sum(wk * Fraction(int(t.sum()), t.size) for wk, t in zip(_fr_weights(a, weight), a))
    )
    method = MOMENTS if shared_episodes else NESTED
    if s < 2 or min(t.shape[1] for t in a) < 2:
        return Rate(est, math.nan, math.nan, math.nan, math.nan, s, n_ep, method, "one seed")
    note = ""
    if all(_constant(t) for t in a):
        var = sum(wk**2 * _jeffreys_var(t) / t.size for wk, t in zip(w, a))
        note = "constant outcomes: the smoothed binomial variance"
    else:
        vs, qs = _seed_term(a, w, nested=not shared_episodes)
        var = max(0.0, vs - qs) + qs
        if shared_episodes:
            for wk, t in zip(w, a):
                within = _resid_ms(t) / s
                var += wk**2 * max(0.0, float(_var(t.mean(0))) - within) / t.shape[1]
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
    from statsmodels.stats.multitest import multipletests

    p = np.array([r.p for r in results], float)
    q = np.full(len(p), math.nan)
    ok = ~np.isnan(p)
    if ok.any():
        q[ok] = multipletests(p[ok], method="holm")[1]
    return [replace(r, p_holm=float(x), family=family) for r, x in zip(results, q)]
