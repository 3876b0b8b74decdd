"""Inference with seeds and episodes random (pimpcs.analysis.inference) against hand cases,
independent computations (scipy, statsmodels, the bootstrap's exact variance) and simulation."""

import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from scipy.special import expit

from pimpcs.analysis.bootstrap import pigeonhole
from pimpcs.analysis.inference import (
    CEILING,
    MOMENTS,
    NESTED,
    PIGEONHOLE,
    compare,
    holm,
    rate,
    verdict,
)
from pimpcs.analysis.outcome_tables import EpisodeMismatch, outcome_tables
from pimpcs.analysis.power import mde

S, N = 10, 100


def _control(s: int = S, n: int = N) -> np.ndarray:
    """Every seed lands the first half of the episodes."""
    return np.tile(np.arange(n) < n // 2, (s, 1)).astype(int)


def test_one_extra_landing_per_seed_on_the_same_episode_is_not_significant():
    b = _control()
    a = b.copy()
    a[:, 60] = 1  # every seed lands episode 60 too: 10 extra landings, all on one episode
    r = compare(a, b)
    assert r.estimate == pytest.approx(0.01) and r.method.startswith(MOMENTS)
    # independent: the only variation is between episodes (one episode +1, 99 at 0); the t over
    # the 100 episode means has se = sqrt(var / 100) = 0.01, t = 1, on min(S, N) - 1 = 9 dof
    c = a.mean(0) - b.mean(0)
    se = c.std(ddof=1) / math.sqrt(N)
    assert se == pytest.approx(0.01) and r.se == pytest.approx(se)
    assert r.p == pytest.approx(2 * stats.t.sf(1.0, 9))
    assert r.p == pytest.approx(0.3434, abs=1e-4) and r.p > 0.05
    assert r.var_seed == 0.0 and r.ci_low < 0 < r.ci_high


def test_one_extra_landing_per_seed_on_different_episodes_is_no_smaller_than_a_sign_test():
    b = _control()
    a = b.copy()
    a[np.arange(S), 60 + np.arange(S)] = 1  # seed s lands episode 60 + s too
    r = compare(a, b)
    assert r.estimate == pytest.approx(0.01)
    sign = stats.binomtest(S, S, 0.5).pvalue  # every seed better: 2 * 0.5^10
    assert sign == pytest.approx(2 * 0.5**10)
    assert r.p >= sign and r.p > 1e-3
    # by hand: no seed and no estimable episode variance (its mean square 0.00909 is below the
    # interaction's 1/99), so the binomial term alone: MS_res = 9 / (9 * 99), se^2 = MS_res / 1000
    se = math.sqrt(1 / 99 / (S * N))
    assert r.se == pytest.approx(se) and r.p == pytest.approx(2 * stats.t.sf(0.01 / se, 9))
    assert r.p == pytest.approx(0.0118, abs=1e-4)
    # the old paired t test over seed means: every seed's difference is 0.01, sd 0 (or rounding)
    d = a.mean(1) - b.mean(1)
    assert d.std(ddof=1) < 1e-15


def _real_effect(rng: np.random.Generator, k: int = 1, delta: float = 0.1):
    """Per scenario a (seeds, episodes) pair with seed effects (shared by the seed's two
    controllers, sd 1 on the logit, plus each controller's own, sd 0.15), episode effects (sd
    1.5, and each controller's own, sd 0.3), and the treatment ``delta`` higher everywhere."""
    u = rng.normal(0, 1.0, (S, 1))
    us = rng.normal(0, 0.15, (2, S, 1))
    a, b = [], []
    for _ in range(k):
        v, w = rng.normal(0, 1.5, (1, N)), rng.normal(0, 0.3, (2, 1, N))
        p = (1 - delta) * expit(0.5 + u + us + v + w)
        p[0] += delta
        y = (rng.random(p.shape) < p).astype(int)
        a.append(y[0])
        b.append(y[1])
    return a, b


def test_a_real_effect_over_a_thousand_episodes_is_significant():
    a, b = _real_effect(np.random.default_rng(0))
    r = compare(a, b)
    assert r.n_seeds == S and r.n_episodes == N
    assert r.estimate == pytest.approx(0.105) and r.p < 0.005
    assert 0 < r.ci_low < 0.1 < r.ci_high and r.var_seed + r.var_episode > 0
    # the suite: 10 scenarios x 100 episodes per seed, episodes nested in scenarios
    a, b = _real_effect(np.random.default_rng(1), k=10)
    r = compare(a, b)
    assert r.n_scenarios == 10 and r.n_episodes == 1000
    assert r.estimate == pytest.approx(np.mean([x.mean() - y.mean() for x, y in zip(a, b)]))
    assert r.p < 1e-4 and r.ci_low > 0.05 and r.mde < 0.1
    assert compare(a, b, method=PIGEONHOLE).p < 1e-3


def test_identical_outcomes_give_p_one_and_equal_differences_never_a_rounding_t():
    rng = np.random.default_rng(2)
    b = (rng.random((S, N)) < 0.6).astype(int)
    r = compare(b, b)
    assert r.estimate == 0.0 and r.p == 1.0 and not r.at_ceiling
    assert r.mde > 0 and verdict(r) == "no difference detected"
    # balanced: each seed trades one landing for one loss, every seed's difference exactly 0
    a = b.copy()
    for s in range(S):
        a[s, np.flatnonzero(b[s])[0]] = 0
        a[s, np.flatnonzero(~b[s].astype(bool))[0]] = 1
    assert (a != b).sum() == 2 * S and compare(a, b).p == 1.0
    # equal per-seed differences k / n (the shapes where a t test over seeds met sd ~ 1e-17):
    # the seed variance is exactly 0 and the p-value the episodes' (k extra on the same episodes)
    for s in (3, 5, 10):
        for n in (30, 50, 100, 200):
            for k in (1, 2, 3, 7):
                b = _control(s, n)
                a = b.copy()
                a[:, n // 2 : n // 2 + k] = 1
                r = compare(a, b)
                c = a.mean(0) - b.mean(0)
                t = stats.ttest_1samp(c, 0.0).statistic
                assert r.var_seed == 0.0 and r.estimate == pytest.approx(k / n)
                assert r.p == pytest.approx(2 * stats.t.sf(t, min(s, n) - 1), rel=1e-9)


def test_the_ceiling_is_said_not_an_mde_of_zero():
    one, zero = np.ones((S, N), int), np.zeros((S, N), int)
    for x in (one, zero):
        r = compare(x, x)
        assert r.at_ceiling and math.isnan(r.mde) and r.p == 1.0
        assert verdict(r) == CEILING and CEILING in r.note
    # one scenario at the ceiling, another not: the suite is not, its MDE comes from the other
    b = _control()
    r = compare([one, b], [one, b])
    assert not r.at_ceiling and r.mde > 0 and r.p == 1.0
    # near the ceiling (one failure in 1,000) is not at it: a positive MDE
    a = one.copy()
    a[3, 7] = 0
    r = compare(a, one)
    assert not r.at_ceiling and 0 < r.mde < 0.1 and r.p > 0.05
    # all against nothing: the differences are constant, the smoothed binomial variance stands in
    r = compare(one, zero)
    assert r.estimate == 1.0 and r.p < 1e-10 and r.se > 0 and r.mde > 0 and "constant" in r.note


def test_mde_is_the_power_calculation_of_the_design():
    ta, tb = stats.t.ppf(0.975, 9), stats.t.ppf(0.8, 9)
    v = 0.002 / 10 + 0.01 / 100 + 0.4 / 1000
    assert mde(10, 100, 0.002, 0.4, 0.01) == pytest.approx((ta + tb) * math.sqrt(v))
    # unpaired seeds: both controllers' seed variance
    v2 = 2 * 0.002 / 10 + 0.4 / 1000
    assert mde(10, 100, 0.002, 0.4, paired=False) == pytest.approx((ta + tb) * math.sqrt(v2))
    assert math.isnan(mde(1, 100, 0.002, 0.4)) and math.isnan(mde(10, 100, 0.0, 0.0))
    # more seeds, a smaller MDE; the binomial term alone never gives 0
    assert mde(20, 100, 0.002, 0.4) < mde(10, 100, 0.002, 0.4)
    assert mde(10, 100, 0.0, 0.25) > 0
    # a comparison's MDE: the design's components, the binomial term from the two rates
    b = _control()
    a = b.copy()
    a[np.arange(S), 60 + np.arange(S)] = 1
    r = compare(a, b)
    pa, pb = (a.sum() + 0.5) / (a.size + 1), (b.sum() + 0.5) / (b.size + 1)
    binom = pa * (1 - pa) + pb * (1 - pb)
    assert r.mde == pytest.approx(mde(S, N, r.var_seed * S, binom, r.var_episode * N))


def test_mde_has_at_least_its_power_in_simulation():
    """Designs as in the false-positive check; at a true difference of the median MDE the test
    rejects at 0.05 in at least 80% of them (the binomial bound makes the MDE conservative)."""
    rng = np.random.default_rng(5)
    y0 = _null_designs(rng, 150, S, N, 1.0, 1.0, 1.0)
    m = float(np.median([compare(y[0], y[1]).mde for y in y0]))
    y1 = _null_designs(rng, 150, S, N, 1.0, 1.0, 1.0, delta=m)
    power = np.mean([compare(y[0], y[1]).p < 0.05 for y in y1])
    assert 0.1 < m < 0.4 and power >= 0.8


def _null_designs(rng, r, s, n, su, sv, sw, mu=0.0, delta=0.0):
    """``r`` designs of two controllers x ``s`` seeds x ``n`` episodes, logit success
    ``mu + u_cs + v_e + w_ce`` (each controller's own seed effects, sd ``su``; episode effects
    shared, sd ``sv``, and each controller's own, sd ``sw``): the two have the same success
    rate over seeds and episodes, though on any one set of episodes they differ. ``delta``:
    the treatment that much higher."""
    u = rng.normal(0, su, (r, 2, s, 1))
    v = rng.normal(0, sv, (r, 1, 1, n))
    w = rng.normal(0, sw, (r, 2, 1, n))
    p = (1 - delta) * expit(mu + u + v + w)
    p[:, 0] += delta
    return (rng.random(p.shape) < p).astype(int)


def test_false_positive_rate_under_the_null_with_seed_and_episode_effects():
    rng = np.random.default_rng(6)
    for su, sv, sw, mu in ((1.0, 1.0, 1.0, 0.0), (0.5, 0.5, 1.5, 0.0), (0.5, 2.0, 0.5, 1.5)):
        y = _null_designs(rng, 300, S, N, su, sv, sw, mu)
        p = np.array([compare(x[0], x[1]).p for x in y])
        assert 0.01 < (p < 0.05).mean() <= 0.07  # valid, and not a test that never rejects
        if mu == 0 and su == sv:  # the seeds as independent draws (unpaired)
            q = np.array([compare(x[0], x[1], paired_seeds=False).p for x in y])
            assert (q < 0.05).mean() <= 0.07
    # where the controllers differ by episode (sw large) the t test over seed means, which
    # holds the episodes fixed, rejects far too often on the same designs
    y = _null_designs(rng, 300, S, N, 0.5, 0.5, 1.5)
    d = (y[:, 0] - y[:, 1]).mean(2)
    assert (stats.ttest_1samp(d, 0.0, axis=1).pvalue < 0.05).mean() > 0.09
    # few seeds, few episodes; and a suite of 3 scenarios x 40 episodes
    y = _null_designs(rng, 300, 3, 30, 1.0, 1.0, 1.0)
    assert (np.array([compare(x[0], x[1]).p for x in y]) < 0.05).mean() <= 0.07
    ys = [_null_designs(rng, 300, 5, 40, 1.0, 1.0, 1.0, mu) for mu in (-1.0, 0.0, 2.0)]
    p = np.array([compare([t[i, 0] for t in ys], [t[i, 1] for t in ys]).p for i in range(300)])
    assert (p < 0.05).mean() <= 0.07


def test_variance_components_match_a_two_way_anova():
    """The moment estimates against statsmodels' two-way additive ANOVA of the differences:
    Var = (max(0, MS_seed - MS_res) + max(0, MS_episode - MS_res) + MS_res) / (S N)."""
    import statsmodels.formula.api as smf
    from statsmodels.stats.anova import anova_lm

    rng = np.random.default_rng(8)
    y = _null_designs(rng, 1, 6, 40, 1.0, 1.0, 1.0, delta=0.2)[0]
    d = y[0] - y[1]
    s, e = np.indices(d.shape)
    df = pd.DataFrame({"d": d.ravel(), "seed": s.ravel(), "ep": e.ravel()})
    t = anova_lm(smf.ols("d ~ C(seed) + C(ep)", df).fit())
    ms = t["mean_sq"]
    ms_s, ms_e, ms_r = ms["C(seed)"], ms["C(ep)"], ms["Residual"]
    var = (max(0, ms_s - ms_r) + max(0, ms_e - ms_r) + ms_r) / d.size
    r = compare(y[0], y[1])
    assert r.se**2 == pytest.approx(var, rel=1e-9) and r.df == 5
    assert r.var_cell == pytest.approx(ms_r / d.size)
    assert r.var_seed == pytest.approx(max(0, ms_s - ms_r) / d.size)


def test_pigeonhole_bootstrap_has_its_exact_variance():
    """Owen's pigeonhole bootstrap (seed counts c, episode counts e, multinomial): the variance
    of c'De / (S N) is, exactly, (tr(C D E D') + (D1)'C(D1) + (1'D)E(D'1)) / (S N)^2 with C, E
    the multinomial covariances I - J/S, I - J/N. Its variance exceeds the moment estimate (it
    over-counts the interaction, Owen 2007)."""
    rng = np.random.default_rng(9)
    y = _null_designs(rng, 1, 8, 60, 1.0, 1.0, 1.0, delta=0.1)[0]
    d = (y[0] - y[1]).astype(float)
    s, n = d.shape
    c, e = np.eye(s) - 1 / s, np.eye(n) - 1 / n
    exact = (np.trace(c @ d @ e @ d.T) + d.sum(1) @ c @ d.sum(1) + d.sum(0) @ e @ d.sum(0)) / (
        s * n
    ) ** 2
    boot = pigeonhole(y[0], y[1], n_boot=20000, rng=1)
    assert boot.mean() == pytest.approx(d.mean(), abs=0.01)
    assert boot.var(ddof=1) == pytest.approx(exact, rel=0.05)
    r = compare(y[0], y[1])
    assert r.se**2 < exact < 3 * r.se**2
    rb = compare(y[0], y[1], method=PIGEONHOLE, n_boot=4000)
    assert rb.method.startswith(PIGEONHOLE) and rb.estimate == r.estimate
    assert rb.se**2 == pytest.approx(exact, rel=0.1)


def test_unpaired_seeds_and_nested_episodes():
    rng = np.random.default_rng(10)
    y = _null_designs(rng, 1, 8, 50, 1.0, 1.0, 0.5)[0]
    r = compare(y[0][:5], y[1], paired_seeds=False)
    assert (r.n_seeds, r.n_seeds_control) == (5, 8) and "unpaired" in r.method and r.df == 4
    assert r.estimate == pytest.approx(y[0][:5].mean() - y[1].mean())
    with pytest.raises(ValueError, match="paired seeds"):
        compare(y[0][:5], y[1])
    # each seed its own episodes (nested): with a large seed effect the truncation is idle and
    # the test is the t test over the seeds' differences
    b = _control(6, 50)
    a = b.copy()
    for s, k in enumerate((2, 9, 4, 15, 1, 7)):
        a[s, 25 : 25 + k] = 1
    r = compare(a, b, shared_episodes=False)
    t = stats.ttest_1samp(a.mean(1) - b.mean(1), 0.0)
    assert r.method.startswith(NESTED) and r.df == 5
    assert r.p == pytest.approx(t.pvalue)
    assert r.se == pytest.approx((a.mean(1) - b.mean(1)).std(ddof=1) / math.sqrt(6))
    assert compare(b, b, shared_episodes=False).p == 1.0
    # one seed: the seed variance is not estimable, no test
    r = compare(a[:1], b[:1])
    assert math.isnan(r.p) and math.isnan(r.mde) and "one seed" in r.note
    assert verdict(r) == "not testable"


def test_holm_over_one_named_family():
    b = _control()
    a = b.copy()
    a[:, 60] = 1
    rs = [compare(a, b)] * 4
    ps = [0.01, 0.04, 0.03, 0.005]
    rs = [replace(r, p=p) for r, p in zip(rs, ps)] + [replace(rs[0], p=math.nan)]
    out = holm(rs, "report X: 4 comparisons")
    # sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 -> 0.02, 0.03, 0.06, 0.04 -> monotone
    assert [o.p_holm for o in out[:4]] == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert math.isnan(out[4].p_holm) and {o.family for o in out} == {"report X: 4 comparisons"}
    assert verdict(out[3]) == "higher" and verdict(out[1]) == "no difference detected"


def test_one_controllers_rate_with_seeds_and_episodes_random():
    import statsmodels.formula.api as smf
    from statsmodels.stats.anova import anova_lm

    rng = np.random.default_rng(11)
    y = _null_designs(rng, 1, 6, 40, 1.0, 1.0, 0.0)[0, 0]
    s, e = np.indices(y.shape)
    df = pd.DataFrame({"y": y.ravel(), "seed": s.ravel(), "ep": e.ravel()})
    ms = anova_lm(smf.ols("y ~ C(seed) + C(ep)", df).fit())["mean_sq"]
    ms_s, ms_e, ms_r = ms["C(seed)"], ms["C(ep)"], ms["Residual"]
    r = rate(y)
    assert r.estimate == pytest.approx(y.mean()) and r.df == 5
    assert r.se**2 == pytest.approx(
        (max(0, ms_s - ms_r) + max(0, ms_e - ms_r) + ms_r) / y.size, rel=1e-9
    )
    assert r.ci_low == pytest.approx(y.mean() - stats.t.ppf(0.975, 5) * r.se)
    # all landed: not a zero-width interval
    r = rate(np.ones((5, 50), int))
    assert r.estimate == 1.0 and r.ci_high == 1.0 and 0.98 < r.ci_low < 1.0
    # coverage: success probability 0.5 + u_s + v_e (uniform seed and episode effects, so the
    # rate over seeds and episodes is exactly 0.5)
    u = rng.uniform(-0.03, 0.03, (300, 10, 1))
    v = rng.uniform(-0.45, 0.45, (300, 1, 100))
    ys = (rng.random((300, 10, 100)) < 0.5 + u + v).astype(int)
    cover = np.mean([(r := rate(t)).ci_low <= 0.5 <= r.ci_high for t in ys])
    # the t interval over seed rates alone holds the episodes fixed: it covers far less often
    m, h = ys.mean(2).mean(1), stats.t.ppf(0.975, 9) * ys.mean(2).std(1, ddof=1) / math.sqrt(10)
    assert cover >= 0.93 and np.mean(np.abs(m - 0.5) <= h) < 0.85


def _run(keys: dict[str, str], success: dict[str, list[int]]) -> dict:
    return {"scenarios": {sc: {"key": keys[sc], "success": success[sc]} for sc in keys}}


def test_outcome_tables_from_runs():
    a = [_run({"x": "k", "y": "m"}, {"x": [1, 0, 1], "y": [1, 1]}) for _ in range(3)]
    b = [_run({"x": "k", "y": "m"}, {"x": [0, 0, 1], "y": [0, 1]}) for _ in range(3)]
    ta, tb, shared = outcome_tables(a, b, ["x", "y"], "success")
    assert shared and [t.shape for t in ta] == [(3, 3), (3, 2)]
    assert (ta[0][1] == [1, 0, 1]).all() and (tb[1][2] == [0, 1]).all()
    # each seed its own episodes, the two controllers' seed s alike: nested
    a = [_run({"x": f"k{s}"}, {"x": [1, 0]}) for s in range(3)]
    b = [_run({"x": f"k{s}"}, {"x": [0, 0]}) for s in range(3)]
    assert outcome_tables(a, b, ["x"], "success")[2] is False
    with pytest.raises(EpisodeMismatch, match="different episodes"):
        outcome_tables(a, b, ["x"], "success", paired_seeds=False)
    with pytest.raises(EpisodeMismatch, match="different episodes"):
        outcome_tables(a, b[::-1], ["x"], "success")
    with pytest.raises(EpisodeMismatch, match="missing"):
        outcome_tables(a, b, ["x", "y"], "success")
    with pytest.raises(EpisodeMismatch, match="numbers of episodes"):
        outcome_tables(a, [_run({"x": "k0"}, {"x": [0]})] * 3, ["x"], "success")
