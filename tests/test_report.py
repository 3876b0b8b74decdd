"""Report formatting on hand-made run tables (no MLflow): Table I, the scenario tables, the
verdicts (with the formal claim where runs proved their controllers) and the suite split (the
cells and the dose-response: tests/test_report_cells.py)."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from pimpcs.analysis import dose
from pimpcs.analysis.inference import MOMENTS, NESTED
from pimpcs.analysis.markdown_tables import fmt_interval, markdown_table, scenario_tables
from pimpcs.analysis.paired import RANDOM, random_effects
from pimpcs.analysis.report import write_report
from pimpcs.analysis.summaries import summarise
from pimpcs.analysis.sweep_records import load_outcomes
from pimpcs.analysis.table_i import PAPER
from pimpcs.analysis.verdicts import (
    CONCLUSIONS,
    verdict_legend,
    verdict_sets,
    verdict_table,
    verdicts,
)
from tests.report_runs import P_RANDOM, SE_RANDOM, outcome, paired_sweep


def _runs(rows):
    return pd.DataFrame(rows)


def test_custom_controller_tag_and_one_seed():
    df = _runs(
        [
            {"controller": "tuned", "status": "FINISHED", "success_rate": 0.9, "safe_rate": 1.0},
            {"controller": "7", "status": "FINISHED", "success_rate": 0.8, "safe_rate": 0.7},
            {"controller": "7", "status": "FINISHED", "success_rate": 1.0, "safe_rate": 0.9},
        ]
    )
    t = summarise(df)  # a non-number tag used to crash on int(c)
    assert list(t.controller) == ["7", "tuned"]
    tuned = t[t.controller == "tuned"].iloc[0]
    assert tuned.aux == "" and tuned.losses == "tuned" and tuned.n_seeds == 1
    assert math.isnan(tuned.success_rate_ci95)
    assert fmt_interval(tuned.success_rate, tuned.success_rate_ci95, 2) == "0.90 ± n/a (1 seed)"
    seven = t[t.controller == "7"].iloc[0]
    # two seeds: t(0.975, 1) * sd / sqrt(2) = 12.706 * 0.1414 / 1.414
    assert np.isclose(seven.success_rate_ci95, 12.7062 * 0.1)


def test_verdict_with_one_seed_says_so():
    df = _runs(
        [
            {
                "controller": c,
                "status": "FINISHED",
                "success_rate": v,
                "safe_rate": v,
                "tracking_error": 0.1,
            }
            for c, v in (("1", 0.5), ("2", 0.6))
        ]
    )
    ev = verdicts(df)[0]["evidence"]
    assert ev == [
        "success_rate no2 - no1 = +0.1 n/a; Welch (unpaired) (no seed tags): p=n/a, "
        "Holm p=n/a, MDE n/a, 0 paired episodes, 1 seeds"
    ]


def test_scenario_table_rows_are_controllers_then_baselines():
    df = _runs(
        [
            {
                "controller": "1",
                "status": "FINISHED",
                "wind/success_rate": 0.5,
                "wind/safe_rate": 1.0,
                "gust/success_rate": 0.2,
                "val/wind/success_rate": 0.1,
                "suite_success_rate": 0.3,
            },
            {
                "controller": "1",
                "status": "FINISHED",
                "wind/success_rate": 0.7,
                "wind/safe_rate": 1.0,
                "val/wind/success_rate": 0.1,
                "suite_success_rate": 0.3,
            },
        ]
    )
    base = {"mpc": {"wind": {"success_rate": 1.0, "safe_rate": 1.0, "cost_ratio": 1.0}}}
    md, t = scenario_tables(df, base)
    assert "### wind" in md and "### val" not in md and "### all" not in md
    assert "### gust" in md  # every scenario's heading, not only the first
    assert "| no1 | 2 | 0.60 ± 1.27 | 1.00 ± 0.00 |" in md
    assert "| mpc (baseline) | - | 1.00 | 1.00 | 1.000 | n/a | n/a |" in md
    assert list(t[t.scenario == "wind"].controller) == ["1", "mpc"]


def test_verdicts_with_seeds_and_episodes_random_with_holm():
    df, outcomes = paired_sweep()
    v, v_all = verdict_sets(df, ["", "suite_"], outcomes)
    (c,) = v[0]["tests"]  # claim 1 with No. 1 and 2 only: success No. 2 - No. 1
    assert random_effects(c) and (c.n10, c.n01, c.n_pairs, c.n_seeds) == (6, 2, 20, 2)
    assert c.test == f"{RANDOM} ({MOMENTS}, paired seeds)" and c.df == 1
    assert c.effect == pytest.approx(0.2) and c.p == pytest.approx(P_RANDOM)
    assert c.ci == pytest.approx((0.2 - 12.706205 * SE_RANDOM, 0.2 + 12.706205 * SE_RANDOM))
    # the design's MDE: the seed (0.2 - MS_r) / 20 and episode (0.68889 - MS_r) / 20 components
    # and the binomial variance of the smoothed rates 14.5/21 and 10.5/21 over the 20 cells
    pa, pb = 14.5 / 21, 10.5 / 21
    v_design = (0.2 - 0.8 / 9) / 20 + (3.1 / 9 * 2 - 0.8 / 9) / 20
    v_design += (pa * (1 - pa) + pb * (1 - pb)) / 20
    assert c.mde == pytest.approx((12.706205 + 1.376382) * math.sqrt(v_design), rel=1e-6)
    # beside it, McNemar: 2 * sum_{k >= 6} C(8, k) / 2^8 = 2 * 37 / 256
    assert c.p_episodes == pytest.approx(74 / 256)
    # the family is the whole report: nominal and suite_ (wind: both land every episode, at
    # the ceiling there; the suite's mean halves the effect and the standard error: the same
    # t), two p-values of 0.5; Holm: min(1, 2 p) each, the family named
    assert c.p_holm == pytest.approx(min(1.0, 2 * P_RANDOM))
    assert c.family == "every comparison of the Table I verdicts (nominal and suite; 2 comparisons)"
    (c_all,) = v_all[0]["tests"]
    assert (c_all.n10, c_all.n01, c_all.n_pairs) == (6, 2, 40) and not c_all.at_ceiling
    assert c_all.effect == pytest.approx(0.1) and c_all.p == pytest.approx(P_RANDOM)
    assert c_all.family == c.family
    assert v[0]["verdict"] == "not supported"
    line = v[0]["evidence"][0]
    assert line.startswith("success_rate no2 - no1 = +0.2 [")
    assert f"{RANDOM} ({MOMENTS}, paired seeds): p=0.5, Holm p=1, MDE 3.4, " in line
    tail = "20 paired episodes, 2 seeds (n10=6, n01=2; these networks differ (episodes): "
    assert tail + "McNemar p=0.29, not the verdict)" in line
    # alone, the nominal verdicts are their own family: Holm p = raw p
    alone = verdicts(df, "", outcomes)[0]["tests"][0]
    assert alone.p_holm == pytest.approx(P_RANDOM) and "(nominal; 1 comparisons)" in alone.family
    # the legend says what was tested: two-sided, seeds and episodes random, the family
    legend = " ".join(verdict_legend(v + v_all))
    assert "two-sided; seeds and episodes random" in legend and c.family in legend


def test_the_ceiling_is_said_in_the_report():
    # both controllers land every episode of every seed: at the ceiling, no MDE of 0
    df, outcomes = paired_sweep()
    one = {rid: outcome("k", [1] * 10, [1] * 10) for rid in outcomes}
    df = df.assign(success_rate=1.0)
    (c,) = verdicts(df, "", one)[0]["tests"]
    assert c.at_ceiling and math.isnan(c.mde) and c.p == 1.0
    assert "at the ceiling" in verdicts(df, "", one)[0]["evidence"][0]
    table = "\n".join(verdict_table([c]))
    assert "| at the ceiling |" in table


def test_seeds_in_common_or_not():
    # no seed in common: the two controllers' seeds are independent draws, the episodes shared
    df, outcomes = paired_sweep()
    df.loc[df.controller == "2", "seed"] = ["7", "8"]
    (c,) = verdicts(df, "", outcomes)[0]["tests"]
    assert c.test == f"{RANDOM} ({MOMENTS}, unpaired seeds)" and c.n_pairs == 0
    assert c.effect == pytest.approx(0.2) and math.isnan(c.p_episodes)
    # each seed its own episodes, the two controllers' seed s alike: nested
    df, outcomes = paired_sweep()
    for rid in outcomes:
        for o in outcomes[rid]["scenarios"].values():
            o["key"] += rid[-1]  # the seed's own episodes
    (c,) = verdicts(df, "", outcomes)[0]["tests"]
    assert c.test == f"{RANDOM} ({NESTED}, paired seeds)" and c.effect == pytest.approx(0.2)
    # the t over the seeds' differences 0.3, 0.1 (variance 0.02) on 1 dof, the variance of a
    # seed's difference no smaller than its own episodes' (the within-seed variances 4.1 / 9
    # and 2.9 / 9 over 10 episodes: 0.0389): se^2 = 0.0389 / 2
    se = math.sqrt(max(0.02, (4.1 / 9 + 2.9 / 9) / 2 / 10) / 2)
    assert c.p == pytest.approx(2 * stats.t.sf(0.2 / se, 1))


def _sweep_of(flips: list[tuple[int, int]], n: int = 100):
    """No. 1 and 2 over ``len(flips)`` seeds on the same ``n`` episodes: No. 1 lands the first
    n/2, No. 2 lands ``k10`` more of the others and loses ``k01`` of No. 1's in each seed."""
    rows, outcomes = [], {}
    for seed, (k10, k01) in enumerate(flips):
        b = np.arange(n) < n // 2
        a = b.copy()
        a[n // 2 : n // 2 + k10], a[:k01] = True, False
        for c, x in (("1", b), ("2", a)):
            rid = f"r{c}{seed}"
            rows.append({"run_id": rid, "controller": c, "seed": str(seed), "status": "FINISHED",
                         "success_rate": x.mean(), "safe_rate": 1.0})  # fmt: skip
            outcomes[rid] = outcome("k", x.astype(int).tolist(), [1] * n)
    return pd.DataFrame(rows), outcomes


def test_one_lucky_seed_does_not_support_a_claim():
    # seed 0: No. 2 lands 50 more episodes; seeds 1-4 trade 5 for 5: McNemar on 70 against 20
    # says these networks differ (p ~ 1e-7), the test over seeds and episodes does not
    df, outcomes = _sweep_of([(50, 0)] + [(5, 5)] * 4)
    (x,) = [x for x in verdicts(df, "", outcomes) if x["tests"]]
    (c,) = x["tests"]
    assert c.p_episodes < 1e-6 and c.p > 0.3
    assert x["verdict"] == "not supported" and x["significant_for"] == 0
    # small gains in every seed, all on the same 2-3 episodes among 25 losses and 25 gains on
    # the same episodes in every seed: the per-seed t saw them (p < 0.01), but over new
    # episodes they are 3 in 100: not significant
    df, outcomes = _sweep_of([(27, 25), (28, 25), (26, 25), (28, 25), (27, 25)])
    (x,) = [x for x in verdicts(df, "", outcomes) if x["tests"]]
    (c,) = x["tests"]
    assert c.effect == pytest.approx(0.022) and c.p > 0.5 and x["verdict"] == "not supported"
    # a claim is never supported on McNemar alone: supported <=> Holm p < alpha
    rng = np.random.default_rng(0)
    mcnemar_only = 0
    for _ in range(15):
        df, outcomes = _sweep_of(
            [(int(rng.integers(0, 50)), int(rng.integers(0, 20))) for _ in range(4)]
        )
        (x,) = [x for x in verdicts(df, "", outcomes) if x["tests"]]
        (c,) = x["tests"]
        assert (x["verdict"] == "supported") == (c.p_holm < 0.05 and c.effect > 0)
        mcnemar_only += c.p_episodes < 0.05 and x["verdict"] != "supported"
    assert mcnemar_only > 0


def test_continuous_metric_is_paired_over_seeds():
    df = pd.DataFrame(
        [
            {"run_id": f"r{c}{s}", "controller": c, "seed": str(s), "status": "FINISHED",
             "tracking_error": e}
            for c, s, e in (("3", 0, 1.0), ("3", 1, 2.0), ("3", 2, 3.0),
                            ("6", 0, 2.0), ("6", 1, 4.0), ("6", 2, 6.0))
        ]
    )  # fmt: skip
    c = next(t for x in verdicts(df) for t in x["tests"])
    assert c.metric == "tracking_error" and c.test == "paired t (seeds)" and c.n_seeds == 3
    assert c.p == pytest.approx(1 - math.sqrt(12 / 14))  # d = 1, 2, 3: see test_paired


def test_runs_without_outcomes_or_with_other_episodes_fall_back_to_welch():
    df, outcomes = paired_sweep()
    (c,) = verdicts(df, "", {})[0]["tests"]  # old runs: no outcomes.json
    assert c.test == "Welch (unpaired)" and c.note == "runs without outcomes.json"
    assert "Welch (unpaired) (runs without outcomes.json)" in verdicts(df)[0]["evidence"][0]
    df, outcomes = paired_sweep(keys=("k", "other"))
    (c,) = verdicts(df, "", outcomes)[0]["tests"]
    assert c.test == "Welch (unpaired)" and c.note.startswith("not paired: scenario nominal")
    # Welch on the per-seed rates 0.8, 0.6 against 0.5, 0.5
    assert c.effect == pytest.approx(0.2) and c.n_pairs == 0 and math.isnan(c.p_episodes)


def test_nominal_table_shows_the_papers_values():
    df = pd.DataFrame(
        [
            {"controller": str(c), "status": "FINISHED", "success_rate": 0.9, "safe_rate": 0.8,
             "landing_time": 6.0, "tracking_error": 0.02}
            for c in range(1, 9)
        ]
    )  # fmt: skip
    md = markdown_table(summarise(df), paper=True)
    assert "Suc. (paper)" in md and "Tracking (paper)" in md
    # the paper's printed Table I, rows No. 1 and No. 7 (success, safe, time, tracking)
    printed = {1: ["0.76", "0.9", "6.65", "0.035"], 7: ["1", "0.61", "6.26", "0.013"]}
    for c in PAPER:
        row = next(r for r in md.splitlines() if r.startswith(f"| no{c} |"))
        cells = [x.strip() for x in row.split("|")]
        paper = [cells[6], cells[8], cells[10], cells[12]]
        assert all(paper) and paper == printed.get(c, paper)


def test_load_outcomes_from_mlflow(tmp_path):
    import mlflow

    uri = f"sqlite:///{tmp_path / 'm.db'}"
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("t", artifact_location=str(tmp_path / "art"))
    new, old = client.create_run(exp), client.create_run(exp)
    o = outcome("k", [1, 0], [1, 1])
    client.log_text(new.info.run_id, json.dumps(o), "outcomes.json")
    got = load_outcomes(uri, [new.info.run_id, old.info.run_id])
    assert got == {new.info.run_id: o, old.info.run_id: None}


def test_suite_split_by_what_the_expert_solves():
    """The suite apart where the MPC lands >= 0.9 (measured in the run)."""
    from pimpcs.analysis.summaries import suite_split
    from pimpcs.analysis.verdicts import PREFIXES, base_metric, column
    from pimpcs.simulation.metrics import expert_split, split_means

    split = expert_split({"nominal": 1.0, "wind": 0.9, "delay": 0.0, "gust": 0.57})
    assert split == {"expert_solved": ["nominal", "wind"], "beyond_expert": ["delay", "gust"]}
    per = {"nominal": {"success_rate": 1.0, "safe_rate": 1.0},
           "wind": {"success_rate": 0.5, "safe_rate": 1.0},
           "delay": {"success_rate": 1.0, "safe_rate": 0.0},
           "gust": {"success_rate": 0.0, "safe_rate": 0.0}}  # fmt: skip
    m = split_means(per, split)
    assert m["suite_success_rate_expert_solved"] == 0.75
    assert m["suite_success_rate_beyond_expert"] == 0.5
    assert m["suite_safe_rate_beyond_expert"] == 0.0
    assert "suite_success_rate_beyond_expert" not in split_means(per, expert_split({"a": 1.0}))
    assert column("expert_solved", "success_rate") == "suite_success_rate_expert_solved"
    assert base_metric("suite_safe_rate_beyond_expert") == "safe_rate"
    assert base_metric("suite_success_rate") == "success_rate"
    assert PREFIXES == ["", "suite_", "expert_solved", "beyond_expert"]
    # the report: nominal is the expert's (solved), wind beyond it; the verdicts per part
    df, outcomes = paired_sweep()
    for o in outcomes.values():
        o["expert_split"] = {"expert_solved": ["nominal"], "beyond_expert": ["wind"]}
    for i, r in df.iterrows():
        o = outcomes[r.run_id]["scenarios"]
        df.loc[i, "suite_success_rate_expert_solved"] = np.mean(o["nominal"]["success"])
        df.loc[i, "suite_safe_rate_expert_solved"] = 1.0
        df.loc[i, "suite_success_rate_beyond_expert"] = np.mean(o["wind"]["success"])
        df.loc[i, "suite_safe_rate_beyond_expert"] = 1.0
    sets = verdict_sets(df, PREFIXES, outcomes)
    (solved,) = sets[2][0]["tests"]
    (nominal,) = sets[0][0]["tests"]
    assert solved.metric == "suite_success_rate_expert_solved"
    assert solved.effect == pytest.approx(nominal.effect) and solved.p == pytest.approx(nominal.p)
    assert "beyond the expert" in solved.family and solved.family == nominal.family
    t = suite_split(df, outcomes)
    one = t[t.controller == "1"].iloc[0]
    assert one.expert_solved == "nominal" and one.beyond_expert == "wind"
    assert one["expert_solved/success_rate"] == pytest.approx(0.5)
    assert one.rate_ci == dose.RANDOM
    # runs that disagree on the split are not laid side by side
    outcomes["r20"]["expert_split"] = {"expert_solved": ["nominal", "wind"], "beyond_expert": []}
    (c,) = verdict_sets(df, PREFIXES, outcomes)[2][0]["tests"]
    assert "expert split" in c.note or "different scenarios" in c.note


def test_controls_are_labelled_rows_with_their_own_claims(tmp_path):
    """No. 1w / 1t are tested against No. 2 and labelled as controls."""
    df, outcomes = paired_sweep()
    df["controller"] = df.controller.replace({"1": "1w"})
    v = verdicts(df)
    by = {x["claim"][:2]: x for x in v}
    assert by["1."]["comparisons"] == 0 and by["5."]["comparisons"] == 2  # success, safe
    assert [c.control for c in by["5."]["tests"]] == ["1w", "1w"]
    t = summarise(df, "", outcomes)
    assert t[t.controller == "1w"].losses.iloc[0].startswith("control: L1 Jacobian")
    rep = write_report(df, outcomes, {}, tmp_path)
    assert "| no1w | control: L1 Jacobian-weighted" in rep.markdown


def test_scenarios_are_labelled_by_what_the_runs_trained_on():
    """The report marks each scenario in-distribution / same family /
    held-out from the runs' `trained_on` tags."""
    from pimpcs.analysis.distribution import scenario_labels

    lab = scenario_labels(["nominal,wind,mismatch", "nominal,wind,mismatch"],
                          ["nominal", "gust", "mismatch", "delay"])  # fmt: skip
    assert lab == {"nominal": "in-distribution", "gust": "same family",
                   "mismatch": "in-distribution", "delay": "held-out"}  # fmt: skip
    assert scenario_labels(["nominal", "nominal,wind"], ["wind"]) == {
        "wind": "mixed (1 of 2 runs held-out)"
    }
    assert scenario_labels([None, float("nan")], ["wind"]) == {}
    df = _runs([{"controller": "8", "status": "FINISHED", "trained_on": "nominal,wind",
                 "wind/success_rate": 1.0, "delay/success_rate": 0.0}])  # fmt: skip
    md, t = scenario_tables(df, {})
    assert "### wind (in-distribution)" in md and "### delay (held-out)" in md
    assert set(t.distribution) == {"in-distribution", "held-out"}


def test_results_page_names_every_setting_off_the_defaults():
    """The generated page labels a table measured with other settings."""
    from pimpcs.analysis.pages import Source, other_settings, scenario_matrix

    d = {"train.epochs": "200", "eval.test.n": "100", "seed": "0", "loss_set.name": "l1"}
    p = {"train.epochs": "5", "eval.test.n": "100", "seed": "3", "loss_set.name": "l1_l2"}
    assert other_settings(p, d) == ["`train.epochs=5` (default 200)"]
    assert other_settings(d, d) == []
    assert other_settings(p | {"verify.P": "x"}, d) == ["`train.epochs=5` (default 200)"]
    assert Source.parse("ablation:abc") == Source("ablation", "abc")
    assert Source.parse("data-efficiency@cell") == Source("data-efficiency", None, "cell")
    assert Source.parse("e:s1@cell") == Source("e", "s1", "cell")
    scen = pd.DataFrame([
        {"scenario": "wind", "controller": "1", "success_rate": 0.5, "success_rate_ci95": 0.1,
         "safe_rate": 1.0, "safe_rate_ci95": 0.0},
        {"scenario": "wind", "controller": "mpc", "success_rate": 1.0, "safe_rate": 1.0},
    ])  # fmt: skip
    lines = scenario_matrix(scen, {"wind": "held-out"})
    assert lines[0] == "| scenario | no1 | mpc |"  # the one name, as tags and params
    assert lines[2] == "| wind (held-out) | 0.50 ± 0.10 / 1.00 ± 0.00 | 1.00 / 1.00 |"


# ---- the formal claim (the run's verify stage) in the verdicts ----
FRAC = "verify/fraction_of_D"


def _t_half(x: list[float]) -> float:
    """The 95% t half-width over seeds, by its formula."""
    n = len(x)
    sd = math.sqrt(sum((v - sum(x) / n) ** 2 for v in x) / (n - 1))
    return stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)


def _ablation(formal: bool = True) -> pd.DataFrame:
    """no2 and no4 on 4 seeds: rates without outcomes (Welch), the proved share paired by seed."""
    succ = {"2": [0.5, 0.6, 0.7, 0.6], "4": [0.6, 0.5, 0.7, 0.8]}
    frac = {"2": [0.1, 0.2, 0.25, 0.3], "4": [0.5, 0.6, 0.7, 0.65]}
    rows = [
        {"run_id": f"{c}-{s}", "controller": c, "seed": str(s), "status": "FINISHED",
         "success_rate": succ[c][s], "suite_success_rate": succ[c][s] / 2,
         **({FRAC: frac[c][s]} if formal else {})}
        for c in ("2", "4") for s in range(4)
    ]  # fmt: skip
    return pd.DataFrame(rows), succ, frac


def _holm(p: list[float]) -> list[float]:
    """Holm's step-down adjustment, by its definition."""
    order = sorted(range(len(p)), key=lambda i: p[i])
    out, run = [0.0] * len(p), 0.0
    for rank, i in enumerate(order):
        run = max(run, min(1.0, (len(p) - rank) * p[i]))
        out[i] = run
    return out


def test_the_formal_claim_is_a_paired_t_over_seeds_in_the_holm_family():
    df, succ, frac = _ablation()
    nominal, suite = verdict_sets(df, ["", "suite_"], {})
    assert len(nominal) == len(CONCLUSIONS) + 1 and len(suite) == len(CONCLUSIONS)
    formal = nominal[-1]
    assert formal["claim"].startswith("7. (formal)")
    (c,) = formal["tests"]
    d = np.subtract(frac["4"], frac["2"])  # 0.4, 0.4, 0.45, 0.35
    tt = d.mean() / (d.std(ddof=1) / math.sqrt(4))
    p_formal = 2 * stats.t.sf(abs(tt), 3)
    assert (c.metric, c.treatment, c.control, c.n_seeds) == (FRAC, "4", "2", 4)
    assert c.effect == pytest.approx(0.4) and c.p == pytest.approx(p_formal)
    assert c.ci[1] - c.effect == pytest.approx(_t_half(list(d)))
    # Holm over the family: the nominal and suite success comparisons (Welch, no outcomes) and it
    welch = [
        stats.ttest_ind(
            np.multiply(succ["4"], f), np.multiply(succ["2"], f), equal_var=False
        ).pvalue
        for f in (1.0, 0.5)
    ]
    (n_succ,) = nominal[1]["tests"]  # claim 2: L3 raises success, no4 over no2
    (s_succ,) = suite[1]["tests"]
    want = _holm([*welch, p_formal])
    assert [n_succ.p_holm, s_succ.p_holm, c.p_holm] == pytest.approx(want)
    assert formal["verdict"] == "supported" and want[2] < 0.05
    legend = "\n".join(verdict_legend([*nominal, *suite]))
    assert "`verify/fraction_of_D`, 1 comparisons" in legend and "Tracking error" not in legend


def test_without_proofs_the_verdicts_are_unchanged():
    df, succ, _ = _ablation(formal=False)
    nominal, suite = verdict_sets(df, ["", "suite_"], {})
    assert len(nominal) == len(suite) == len(CONCLUSIONS)
    welch = [
        stats.ttest_ind(
            np.multiply(succ["4"], f), np.multiply(succ["2"], f), equal_var=False
        ).pvalue
        for f in (1.0, 0.5)
    ]
    assert [nominal[1]["tests"][0].p_holm, suite[1]["tests"][0].p_holm] == pytest.approx(
        _holm(welch)
    )
