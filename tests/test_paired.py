"""Paired comparisons on the same episodes against hand-computed values."""

import math

import numpy as np
import pytest
from scipy import stats

from pimpcs.evaluation.benchmark import episode_key, episode_outcomes, run_cases
from pimpcs.experiments.paired import (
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
    assert c.effect == pytest.approx(7 / 20) and c.p == pytest.approx(0.0390625)


def test_holm_on_a_hand_list():
    # sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 -> 0.02, 0.03, 0.06, 0.04 -> monotone 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    # NaN (an untestable comparison) is not in the family: m = 2
    out = holm([math.nan, 0.01, 0.04])
    assert math.isnan(out[0]) and out[1:] == pytest.approx([0.02, 0.04])


def test_mde_formula_by_hand():
    # (z_0.975 + z_0.8) sqrt(psi / N) = (1.959964 + 0.841621) * sqrt(0.1 / 1000)
    assert mde(0.1, 1000) == pytest.approx(2.801585 * 0.01, rel=1e-6)
    assert math.isnan(mde(0.0, 1000))
    # the MDE has the power it claims (normal approximation of McNemar's statistic): at
    # d = MDE, P(|Z| > 1.96) with Z ~ N(d / sqrt(psi / N), 1) is 0.8 (the far tail ~ 0)
    d, se = mde(0.1, 1000), math.sqrt(0.1 / 1000)
    assert stats.norm.sf(1.959964 - d / se) == pytest.approx(0.8, abs=1e-4)


def test_bootstrap_ci_matches_the_normal_interval():
    rng = np.random.default_rng(1)
    pairs = []
    for _ in range(5):
        b = rng.random(400) < 0.6
        a = b.copy()
        a[rng.choice(400, 40, replace=False)] ^= True  # discordant both ways, some net gain
        a[:20] = True
        pairs.append((a, b))
    c = paired_binary(pairs)
    psi = (c.n10 + c.n01) / c.n_pairs
    half = 1.959964 * math.sqrt((psi - c.effect**2) / c.n_pairs)  # Var of the paired difference
    lo, hi = c.ci
    assert lo < c.effect < hi
    assert lo == pytest.approx(c.effect - half, abs=0.004)
    assert hi == pytest.approx(c.effect + half, abs=0.004)
    assert paired_binary(pairs).ci == c.ci  # deterministic: same report, same numbers


def test_paired_design_detects_what_welch_over_seeds_cannot():
    """10 seeds x 100 episodes; a seed's training sets both controllers' rate (0.05 to 0.85: a
    large seed-to-seed spread); the treatment lands 12 more episodes than the control and
    loses 2 in every seed: a paired difference of 0.1."""
    rng = np.random.default_rng(0)
    pairs = []
    for r in np.linspace(0.05, 0.85, 10):
        b = rng.permutation(np.arange(100) < round(100 * r))
        a = b.copy()
        a[rng.choice(np.flatnonzero(~b), 12, replace=False)] = True
        a[rng.choice(np.flatnonzero(b), 2, replace=False)] = False
        pairs.append((a, b))
    c = paired_binary(pairs)
    assert (c.n10, c.n01, c.n_pairs, c.n_seeds) == (120, 20, 1000, 10)
    assert c.effect == pytest.approx(0.1)
    assert c.p < 1e-15 and c.ci[0] > 0.05 and c.mde < 0.04
    rates_a = np.array([a.mean() for a, _ in pairs])
    rates_b = np.array([b.mean() for _, b in pairs])
    w = welch(rates_a, rates_b)
    assert w.effect == pytest.approx(0.1) and w.p > 0.3 and w.mde > 0.3
    assert w.ci[0] < 0 < w.ci[1]
    # the per-seed differences are all 0.1: the seed-level test agrees with McNemar
    assert c.p_seeds < 1e-6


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
