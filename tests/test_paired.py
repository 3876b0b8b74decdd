"""Paired comparisons on the same episodes against hand-computed values."""

import math

import numpy as np
import pytest
from scipy import stats

from pimpcs.analysis.paired import (
    SEEDS_EPISODES,
    EpisodeMismatch,
    discordant,
    holm,
    mcnemar_p,
    mde,
    pair_outcomes,
    paired_binary,
    paired_seeds,
    welch,
)
from pimpcs.evaluation.benchmark import episode_key, episode_outcomes, run_cases
from pimpcs.simulation.metrics import safes, successes
from pimpcs.simulation.scenarios import Scenario, SplitSettings, draw
from pimpcs.simulation.simulate import SimSettings


def test_mcnemar_on_hand_made_outcomes():
    # 8 episodes only the treatment lands, 1 only the control, 6 both, 5 neither
    a = np.array([1] * 8 + [0] + [1] * 6 + [0] * 5, bool)
    b = np.array([0] * 8 + [1] + [1] * 6 + [0] * 5, bool)
    assert discordant(a, b) == (8, 1)
    # two-sided exact: 2 * sum_{k >= 8} C(9, k) / 2^9 = 2 * (9 + 1) / 512
    assert mcnemar_p(8, 1) == pytest.approx(0.0390625, abs=1e-12)
    assert mcnemar_p(0, 0) == 1.0
    c = paired_binary([(a, b)])
    assert (c.n10, c.n01, c.n_pairs, c.n_seeds) == (8, 1, 20, 1)
    assert c.effect == pytest.approx(7 / 20) and c.p_episodes == pytest.approx(0.0390625)
    # one seed: no seed-level test, hence no verdict however small McNemar's p
    assert math.isnan(c.p) and math.isnan(c.mde) and c.test == SEEDS_EPISODES


def test_holm_on_a_hand_list():
    # sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 -> 0.02, 0.03, 0.06, 0.04 -> monotone 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    # NaN (an untestable comparison) is not in the family: m = 2
    out = holm([math.nan, 0.01, 0.04])
    assert math.isnan(out[0]) and out[1:] == pytest.approx([0.02, 0.04])


def _seed_pairs(flips: list[tuple[int, int]], n: int = 100) -> list[tuple[np.ndarray, ...]]:
    """Per seed, the control lands the first n/2 episodes; the treatment lands ``k10`` more of
    the others and loses ``k01`` of the control's: a per-seed difference (k10 - k01) / n."""
    pairs = []
    for k10, k01 in flips:
        b = np.arange(n) < n // 2
        a = b.copy()
        a[n // 2 : n // 2 + k10] = True
        a[:k01] = False
        pairs.append((a, b))
    return pairs


def test_mde_formula_by_hand():
    # (t_{0.975, 4} + t_{0.8, 4}) sd / sqrt(5) = (2.776445 + 0.940965) * 0.1 / sqrt(5)
    assert mde(0.1, 5) == pytest.approx(3.717410 * 0.1 / math.sqrt(5), rel=1e-6)
    assert mde(0.1, 5) == pytest.approx(0.166248, abs=1e-6)
    assert math.isnan(mde(0.1, 1)) and mde(0.0, 5) == 0.0
    # the MDE has about the power it claims: at effect = MDE the noncentral t of the paired t
    # test (noncentrality MDE / (sd / sqrt k)) exceeds t_{0.975, k-1} with probability ~0.8
    for k in (5, 10):
        nc = mde(1.0, k) * math.sqrt(k)
        assert stats.nct(k - 1, nc).sf(stats.t.ppf(0.975, k - 1)) == pytest.approx(0.8, abs=0.01)
    # a comparison's MDE is the formula on the sd of its seeds' differences 0.1, 0.2, 0.3
    c = paired_binary(_seed_pairs([(10, 0), (20, 0), (30, 0)]))
    assert c.effect == pytest.approx(0.2) and c.mde == pytest.approx(mde(0.1, 3))
    assert c.mde == pytest.approx((4.302653 + 1.060660) * 0.1 / math.sqrt(3), rel=1e-6)


def test_one_lucky_seed_makes_mcnemar_significant_not_the_seed_level_test():
    # seed 0 lands 50 more episodes, the other 4 trade 5 for 5: pooled n10 = 70, n01 = 20
    c = paired_binary(_seed_pairs([(50, 0)] + [(5, 5)] * 4))
    assert (c.n10, c.n01, c.n_pairs, c.n_seeds) == (70, 20, 500, 5)
    assert c.p_episodes == pytest.approx(stats.binomtest(70, 90).pvalue) and c.p_episodes < 1e-6
    # d = 0.5, 0, 0, 0, 0: mean 0.1, sd 0.2236, t = 0.1 / (0.2236 / sqrt 5) = 1, 4 dof
    assert c.effect == pytest.approx(0.1)
    assert c.p == pytest.approx(2 * stats.t.sf(1.0, 4)) and c.p > 0.3
    assert c.ci[0] < 0 < c.ci[1]
    # the reverse: small, consistent gains (d = 0.02, 0.03, 0.01, 0.03, 0.02) among balanced
    # discordances: the seed-level test sees them, McNemar on 136 against 125 does not
    c = paired_binary(_seed_pairs([(27, 25), (28, 25), (26, 25), (28, 25), (27, 25)]))
    assert (c.n10, c.n01) == (136, 125) and c.p_episodes > 0.5
    assert c.effect == pytest.approx(0.022) and c.p < 0.01


def test_paired_design_detects_what_welch_over_seeds_cannot():
    """10 seeds x 100 episodes; a seed's training sets both controllers' rate (0.05 to 0.85: a
    large seed-to-seed spread); the treatment lands 10 to 14 more episodes than the control
    and loses 2 in every seed: a paired difference of 0.08 to 0.12, 0.1 on average."""
    rng = np.random.default_rng(0)
    pairs = []
    for i, r in enumerate(np.linspace(0.05, 0.85, 10)):
        b = rng.permutation(np.arange(100) < round(100 * r))
        a = b.copy()
        a[rng.choice(np.flatnonzero(~b), 10 + i % 5, replace=False)] = True
        a[rng.choice(np.flatnonzero(b), 2, replace=False)] = False
        pairs.append((a, b))
    c = paired_binary(pairs)
    assert (c.n10, c.n01, c.n_pairs, c.n_seeds) == (120, 20, 1000, 10)
    assert c.effect == pytest.approx(0.1) and c.test == SEEDS_EPISODES
    d = np.array([(a.sum() - b.sum()) / 100 for a, b in pairs])
    assert c.p == pytest.approx(stats.ttest_1samp(d, 0).pvalue) and c.p < 1e-6
    half = stats.t.ppf(0.975, 9) * d.std(ddof=1) / math.sqrt(10)
    assert c.ci == pytest.approx((0.1 - half, 0.1 + half)) and c.ci[0] > 0.05 and c.mde < 0.04
    assert c.p_episodes < 1e-15
    rates_a = np.array([a.mean() for a, _ in pairs])
    rates_b = np.array([b.mean() for _, b in pairs])
    w = welch(rates_a, rates_b)
    assert w.effect == pytest.approx(0.1) and w.p > 0.3 and w.mde > 0.3
    assert w.ci[0] < 0 < w.ci[1]


def test_paired_t_over_seeds_by_hand():
    # d = 1, 2, 3: t = 2 / (1 / sqrt 3) = sqrt 12, 2 dof: p = 1 - t / sqrt(t^2 + 2)
    c = paired_seeds(np.array([2.0, 4.0, 6.0, np.nan]), np.array([1.0, 2.0, 3.0, 5.0]))
    assert c.n_seeds == 3 and c.effect == pytest.approx(2.0)
    assert c.p == pytest.approx(1 - math.sqrt(12 / 14), rel=1e-9)
    assert c.ci == pytest.approx((2 - 4.302653 / math.sqrt(3), 2 + 4.302653 / math.sqrt(3)))


def _outcomes(key: str, success: list[int], safe: list[int] | None = None) -> dict:
    return {
        "format": 1,
        "split": "test",
        "scenarios": {
            "nominal": {"key": key, "n": len(success), "success": success, "safe": safe or success}
        },
    }


def test_runs_with_different_episodes_are_refused():
    a, b = _outcomes("k1", [1, 0, 1]), _outcomes("k1", [0, 0, 1])
    xa, xb = pair_outcomes(a, b, ["nominal"], "success")
    assert discordant(xa, xb) == (1, 0)
    with pytest.raises(EpisodeMismatch, match="different episodes"):
        pair_outcomes(a, _outcomes("k2", [0, 0, 1]), ["nominal"], "success")
    with pytest.raises(EpisodeMismatch, match="different episodes"):
        pair_outcomes(a, _outcomes("k1", [0, 0]), ["nominal"], "success")
    with pytest.raises(EpisodeMismatch, match="missing"):
        pair_outcomes(a, b, ["nominal", "wind"], "success")


def test_episode_outcomes_are_what_a_run_logs(params):
    p, sim = params, SimSettings(steps=30)
    sc = Scenario(name="nominal")
    case = draw(sc, "test", SplitSettings(6, 2), sim.steps, p)
    (roll,) = run_cases(lambda s: np.zeros((len(s), p.nu)), [case], p, sim)
    out = episode_outcomes([case], [roll], p)
    o = out["scenarios"]["nominal"]
    assert out["split"] == "test" and o["n"] == 6
    assert o["success"] == successes(roll.states, p).astype(int).tolist()
    assert o["safe"] == safes(roll.states, p).astype(int).tolist()
    # the same settings draw the same episodes (any controller, any training seed) ...
    assert o["key"] == episode_key(draw(sc, "test", SplitSettings(6, 2), sim.steps, p))
    # ... another split seed or scenario seed other episodes
    assert o["key"] != episode_key(draw(sc, "test", SplitSettings(6, 3), sim.steps, p))
    other = Scenario(name="nominal", seed=1)
    assert o["key"] != episode_key(draw(other, "test", SplitSettings(6, 2), sim.steps, p))


def test_the_reports_rate_test_treats_seeds_and_episodes_as_random():
    """paired.binary (the report's default) against paired_binary (the former: a t over seeds
    that holds the episodes fixed) on the issue's hand cases: 10 seeds, 100 episodes, one
    extra landing per seed."""
    from pimpcs.analysis.paired import RANDOM, binary, random_effects

    b = np.tile(np.arange(100) < 50, (10, 1))
    same, spread = b.copy(), b.copy()
    same[:, 60] = True  # the same episode in every seed
    spread[np.arange(10), 60 + np.arange(10)] = True  # 10 different episodes
    for a in (same, spread):
        old = paired_binary(list(zip(a, b)))
        assert old.effect == pytest.approx(0.01) and (old.p < 1e-100 or old.p == 0.0)
    c = binary([same.astype(int)], [b.astype(int)])
    assert random_effects(c) and c.test.startswith(RANDOM) and c.p > 0.05
    assert (c.n10, c.n01, c.n_pairs, c.n_seeds) == (10, 0, 1000, 10)
    assert c.p_episodes == pytest.approx(2 * 0.5**10)  # McNemar: these networks differ
    c = binary([spread.astype(int)], [b.astype(int)])
    assert c.p >= stats.binomtest(10, 10).pvalue and c.mde > 0 and not c.at_ceiling
