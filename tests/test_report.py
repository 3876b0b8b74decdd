"""Report formatting on hand-made run tables (no MLflow)."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from pimpcs.analysis import dose
from pimpcs.analysis.inference import MOMENTS, NESTED
from pimpcs.analysis.paired import RANDOM, random_effects
from pimpcs.analysis.report import (
    PAPER,
    _fmt,
    build_report,
    cell_key,
    load_outcomes,
    markdown_table,
    scenario_tables,
    summarise,
    write_report,
)
from pimpcs.analysis.verdicts import verdict_legend, verdict_sets, verdict_table, verdicts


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
    assert _fmt(tuned.success_rate, tuned.success_rate_ci95, 2) == "0.90 ± n/a (1 seed)"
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


def _outcome(key, success, safe):
    return {
        "format": 1,
        "split": "test",
        "scenarios": {
            "nominal": {"key": key, "n": len(success), "success": success, "safe": safe},
            "wind": {"key": key + "w", "n": len(success), "success": safe, "safe": safe},
        },
    }


def _paired_sweep(keys=("k", "k")):
    """No. 1 and 2 over 2 seeds on the same 10 episodes; No. 2 lands 4 more and loses 1 in
    seed 0, lands 2 more and loses 1 in seed 1 (n10 = 6, n01 = 2 over the seeds; per-seed
    differences 0.3 and 0.1), equal safe outcomes."""
    b = [1, 1, 1, 1, 1, 0, 0, 0, 0, 0]
    a = {"0": [0, 1, 1, 1, 1, 1, 1, 1, 1, 0], "1": [0, 1, 1, 1, 1, 1, 1, 0, 0, 0]}
    rows, outcomes = [], {}
    for seed in ("0", "1"):
        for c, x, key in (("1", b, keys[0]), ("2", a[seed], keys[1])):
            rid = f"r{c}{seed}"
            rows.append(
                {
                    "run_id": rid,
                    "controller": c,
                    "seed": seed,
                    "status": "FINISHED",
                    "success_rate": np.mean(x),
                    "safe_rate": 1.0,
                    "suite_success_rate": np.mean(x) / 2 + 0.5,
                    "tracking_error": 0.1 if c == "1" else 0.05 + 0.01 * int(seed),
                }
            )
            outcomes[rid] = _outcome(key, x, [1] * 10)
    return pd.DataFrame(rows), outcomes


# seeds and episodes random on _paired_sweep's outcomes (2 seeds x 10 episodes): the two-way
# mean squares of the differences D (seed, episode) are MS_seed = 10 * var(0.3, 0.1) = 0.2,
# MS_episode = 2 * var(episode means -1, 0, 0, 0, 0, 1, 1, .5, .5, 0) = 0.68889 and
# MS_res = 0.8 / 9; Var = (max(0, MS_s - MS_r) + max(0, MS_e - MS_r) + MS_r) / 20 = 0.04:
# se 0.2, t = 0.2 / 0.2 = 1 on min(2, 10) - 1 = 1 dof (Cauchy): p = 0.5
P_RANDOM = 0.5
SE_RANDOM = 0.2


def test_verdicts_with_seeds_and_episodes_random_with_holm():
    df, outcomes = _paired_sweep()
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
    df, outcomes = _paired_sweep()
    one = {rid: _outcome("k", [1] * 10, [1] * 10) for rid in outcomes}
    df = df.assign(success_rate=1.0)
    (c,) = verdicts(df, "", one)[0]["tests"]
    assert c.at_ceiling and math.isnan(c.mde) and c.p == 1.0
    assert "at the ceiling" in verdicts(df, "", one)[0]["evidence"][0]
    table = "\n".join(verdict_table([c]))
    assert "| at the ceiling |" in table


def test_seeds_in_common_or_not():
    # no seed in common: the two controllers' seeds are independent draws, the episodes shared
    df, outcomes = _paired_sweep()
    df.loc[df.controller == "2", "seed"] = ["7", "8"]
    (c,) = verdicts(df, "", outcomes)[0]["tests"]
    assert c.test == f"{RANDOM} ({MOMENTS}, unpaired seeds)" and c.n_pairs == 0
    assert c.effect == pytest.approx(0.2) and math.isnan(c.p_episodes)
    # each seed its own episodes, the two controllers' seed s alike: nested
    df, outcomes = _paired_sweep()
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
            outcomes[rid] = _outcome("k", x.astype(int).tolist(), [1] * n)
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
    df, outcomes = _paired_sweep()
    (c,) = verdicts(df, "", {})[0]["tests"]  # old runs: no outcomes.json
    assert c.test == "Welch (unpaired)" and c.note == "runs without outcomes.json"
    assert "Welch (unpaired) (runs without outcomes.json)" in verdicts(df)[0]["evidence"][0]
    df, outcomes = _paired_sweep(keys=("k", "other"))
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
    o = _outcome("k", [1, 0], [1, 1])
    client.log_text(new.info.run_id, json.dumps(o), "outcomes.json")
    got = load_outcomes(uri, [new.info.run_id, old.info.run_id])
    assert got == {new.info.run_id: o, old.info.run_id: None}


def test_cells_are_sorted_by_their_number():
    assert sorted(["n10", "n273", "n3"], key=cell_key) == ["n3", "n10", "n273"]
    ws = ["w4=1", "w4=0", "w4=10000", "w4=1e-3", "w4=0.1", "w4=100.0"]
    assert sorted(ws, key=cell_key) == ["w4=0", "w4=1e-3", "w4=0.1", "w4=1", "w4=100.0", "w4=10000"]


def test_one_table_and_verdicts_per_cell(tmp_path):
    df, outcomes = _paired_sweep()
    plain = write_report(df, outcomes, {}, tmp_path / "plain")
    # runs without a cell tag: --by cell is the plain report
    same = write_report(df, outcomes, {}, tmp_path / "same", by="cell")
    assert same.markdown == plain.markdown and "## Cell" not in plain.markdown
    assert "cell" not in pd.read_csv(tmp_path / "same" / "table_I.csv").columns
    assert [f.name for f in same.files][-1] == "rates.png"
    # two cells: n10 (a copy of the sweep, its own runs) and n3
    other = df.assign(run_id=df.run_id + "b")
    outcomes |= {rid + "b": o for rid, o in outcomes.items()}
    cells = pd.concat([other.assign(cell="n10"), df.assign(cell="n3")], ignore_index=True)
    rep = write_report(cells, outcomes, {}, tmp_path / "cells", by="cell")
    md = rep.markdown
    assert md.index("## Cell `n3` (4 runs)") < md.index("## Cell `n10` (4 runs)")
    assert md.count("### The paper's conclusions") == 2 and md.count("## How the verdicts") == 1
    assert "### Scenarios" in md and "within each of the 2 cells (4 in all)" in md
    t = pd.read_csv(tmp_path / "cells" / "table_I.csv", dtype={"controller": str})
    assert list(t.columns[:2]) == ["cell", "controller"]
    assert list(zip(t.cell, t.controller)) == [("n3", "1"), ("n3", "2"), ("n10", "1"), ("n10", "2")]
    comp = pd.read_csv(tmp_path / "cells" / "comparisons.csv")
    assert list(comp.cell) == ["n3", "n3", "n10", "n10"] and list(comp.scope[:2]) == [
        "nominal",
        "all",
    ]
    # Holm within each cell (one Table I): 2 equal p-values per cell, each min(1, 2 p)
    assert comp.p_holm.tolist() == pytest.approx([min(1.0, 2 * P_RANDOM)] * 4)
    assert comp.p.tolist() == pytest.approx([P_RANDOM] * 4)
    assert comp.family.str.contains("of cell `n3`").tolist() == [True, True, False, False]
    assert {"rates_n3.png", "rates_n10.png"} <= {f.name for f in rep.files}
    assert all(f.exists() for f in rep.files)


def _dose_runs():
    """No. 3 with w4 off, 1 and 100 in two loss forms, 3 seeds each; one failed run."""
    rates = {  # (forms, weight) -> per-seed (success, safe)
        ("acting", "0"): [(0.5, 0.4), (0.7, 0.6), (0.6, 0.5)],
        ("acting", "1.0"): [(0.6, 0.8), (0.8, 0.8), (0.7, 0.8)],
        ("acting", "100.0"): [(0.2, 1.0), (0.4, 1.0), (0.6, 1.0)],
        ("paper", "0"): [(0.5, 0.4)],
        ("paper", "100.0"): [(0.1, 0.9), (0.3, 0.7), (0.2, 0.8)],
    }
    rows = [
        {"run_id": f"{forms}{w}{s}", "controller": "3", "seed": str(s), "status": "FINISHED",
         "success_rate": suc, "safe_rate": safe, "suite_success_rate": suc / 2,
         "suite_safe_rate": safe / 2, "cell": f"w4={w}", "dose_factor": "w4",
         "dose_weight": w, "loss_forms": forms}
        for (forms, w), per in rates.items()
        for s, (suc, safe) in enumerate(per)
    ]  # fmt: skip
    rows.append(rows[0] | {"run_id": "failed", "status": "FAILED", "success_rate": 0.0})
    return pd.DataFrame(rows)


def test_the_dose_is_chosen_on_the_validation_split_by_hand():
    """val/success_rate per seed; the weight with the best mean wins, ties go to the smaller
    weight, and a higher test figure elsewhere does not matter."""
    rows = []
    val = {("a", 0.0): [0.5, 0.5], ("a", 1.0): [0.7, 0.6], ("a", 100.0): [0.6, 0.7],
           ("b", 0.0): [0.4, 0.4], ("b", 10.0): [0.3, 0.5]}  # fmt: skip
    for (forms, w), vs in val.items():
        for seed, v in enumerate(vs):
            test = 0.9 if (forms, w) == ("a", 0.0) else 0.1  # the test's best is never chosen
            rates = {"success_rate": test, "safe_rate": 1.0, "suite_success_rate": test,
                     "suite_safe_rate": 1.0}  # fmt: skip
            rows.append({"run_id": f"{forms}{w}{seed}", "status": "FINISHED",
                         "controller": "3", "dose_factor": "w4", "dose_weight": str(w),
                         "loss_forms": forms, "val/success_rate": v, **rates})  # fmt: skip
    t = dose.dose_table(pd.DataFrame(rows))
    ch = dose.chosen_on_validation(t)
    assert list(zip(ch.loss_forms, ch.weight)) == [("a", 1.0), ("b", 0.0)]  # a: 0.65 tie
    assert ch.val_success_rate.tolist() == pytest.approx([0.65, 0.4])
    md = "\n".join(dose.section(t))
    assert "w4 = 1 for a forms" in md and "w4 = off for b forms" in md


def test_dose_response_table_by_hand(tmp_path):
    df = _dose_runs()
    t = dose.dose_table(df)
    assert list(zip(t.loss_forms, t.weight)) == [
        ("acting", 0.0), ("acting", 1.0), ("acting", 100.0), ("paper", 0.0), ("paper", 100.0)
    ]  # fmt: skip
    assert list(t.n_seeds) == [3, 3, 3, 1, 3]  # the failed run is left out
    t975 = 4.302653  # t_{0.975, 2}; sd 0.1 over 3 seeds: half-width t975 * 0.1 / sqrt 3
    row = t.iloc[0]  # acting, off: success 0.5, 0.7, 0.6; safe 0.4, 0.6, 0.5
    assert row.success_rate == pytest.approx(0.6) and row.safe_rate == pytest.approx(0.5)
    assert row.success_rate_ci95 == pytest.approx(t975 * 0.1 / math.sqrt(3), rel=1e-6)
    row = t.iloc[2]  # acting, 100: success 0.2, 0.4, 0.6 (sd 0.2); safe all 1 (sd 0)
    assert row.success_rate == pytest.approx(0.4)
    assert row.success_rate_ci95 == pytest.approx(t975 * 0.2 / math.sqrt(3), rel=1e-6)
    assert row.safe_rate == 1.0 and row.safe_rate_ci95 == 0.0
    assert row.suite_success_rate == pytest.approx(0.2)  # the suite's: 0.1, 0.2, 0.3
    assert row.suite_success_rate_ci95 == pytest.approx(t975 * 0.1 / math.sqrt(3), rel=1e-6)
    row = t.iloc[3]  # paper, off: one seed, no interval
    assert row.success_rate == 0.5 and math.isnan(row.success_rate_ci95)
    row = t.iloc[4]  # paper, 100: safe 0.9, 0.7, 0.8
    assert row.safe_rate == pytest.approx(0.8)
    assert row.safe_rate_ci95 == pytest.approx(t975 * 0.1 / math.sqrt(3), rel=1e-6)
    # the report writes it beside the cells' tables, with the figure
    rep = write_report(df, {}, {}, tmp_path, by="cell")
    csv = pd.read_csv(tmp_path / "dose_response.csv")
    assert csv.weight.tolist() == [0.0, 1.0, 100.0, 0.0, 100.0]
    assert csv.success_rate.tolist() == pytest.approx(t.success_rate.tolist())
    assert (tmp_path / "dose_response.png").stat().st_size > 5000
    assert {"dose_response.csv", "dose_response.png"} <= {f.name for f in rep.files}
    md = rep.markdown
    assert (
        "## Dose-response" in md
        and "| w4 | acting | 3 | 100 | 3 | 0.40 ± 0.50 | 1.00 ± 0.00 | 0.20 ± 0.25 | 0.50 ± 0.00 |"
        in md
    )
    assert "| w4 | paper | 3 | off | 1 | 0.50 ± n/a (1 seed) |" in md
    assert (
        md.index("## Cell `w4=0`") < md.index("## Cell `w4=1.0`") < md.index("## Cell `w4=100.0`")
    )
    # without the tags: no dose-response
    plain = write_report(df.drop(columns=["dose_weight"]), {}, {}, tmp_path / "plain")
    assert not {"dose_response.csv", "dose_response.png"} & {f.name for f in plain.files}


def test_report_from_mlflow_reads_the_cell_and_dose_tags(tmp_path):
    import mlflow

    uri = f"sqlite:///{tmp_path / 'm.db'}"
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("dose", artifact_location=str(tmp_path / "art"))
    parent = client.create_run(exp, tags={"sweep_id": "s1", "role": "sweep_parent"})
    for _, r in _dose_runs().iterrows():
        tags = {k: r[k] for k in ("controller", "seed", "cell", "dose_factor", "dose_weight")}
        run = client.create_run(exp, tags={"sweep_id": "s1", "loss_forms": r.loss_forms, **tags})
        for m in ("success_rate", "safe_rate"):
            client.log_metric(run.info.run_id, m, r[m])
        client.set_terminated(run.info.run_id, r.status)
    rep = build_report(uri, "dose", None, tmp_path / "out", by="cell")
    assert rep.markdown.startswith("# Table I regenerated (sweep s1, experiment dose)")
    t = pd.read_csv(tmp_path / "out" / "dose_response.csv")
    assert t.success_rate.tolist() == pytest.approx(
        dose.dose_table(_dose_runs()).success_rate.tolist()
    )
    runs = pd.read_csv(tmp_path / "out" / "runs.csv")
    assert {"cell", "dose_factor", "dose_weight", "loss_forms"} <= set(runs.columns)
    assert parent.info.run_id not in set(runs.run_id)


def test_dose_and_table_i_intervals_with_seeds_and_episodes_random(tmp_path):
    """Runs with per-episode outcomes: the dose points' and Table I's rate intervals are the
    seeds-and-episodes-random ones (inference.rate on the runs' tables); without: t over seeds."""
    from pimpcs.analysis.inference import rate

    df = _dose_runs()
    outcomes = {}
    for rid, r in zip(df.run_id, df.itertuples()):
        x = (np.arange(20) < round(20 * r.success_rate)).astype(int).tolist()
        outcomes[rid] = _outcome("k", x, x)
    df = df.assign(success_rate=[np.mean(outcomes[r]["scenarios"]["nominal"]["success"])
                                 for r in df.run_id])  # fmt: skip
    t = dose.dose_table(df, outcomes)
    assert set(t.ci) == {dose.RANDOM}
    row = t.iloc[2]  # acting, 100: 3 seeds
    runs = df[(df.dose_weight == "100.0") & (df.loss_forms == "acting")].run_id
    tab = np.array([outcomes[r]["scenarios"]["nominal"]["success"] for r in runs])
    want = rate(tab)
    assert row.success_rate == pytest.approx(want.estimate)
    assert row.success_rate_ci95 == pytest.approx(stats.t.ppf(0.975, want.df) * want.se)
    assert "seeds and episodes random" in "\n".join(dose.section(t))
    # no outcomes: the t interval over seeds, said so
    t0 = dose.dose_table(df)
    assert set(t0.ci) == {dose.OVER_SEEDS} and "t over seeds" in "\n".join(dose.section(t0))
    # Table I
    s = summarise(df[df.cell == "w4=100.0"], "", outcomes)
    assert set(s.rate_ci) == {dose.RANDOM}
    rep = write_report(df, outcomes, {}, tmp_path, by="cell")
    assert "success and safe rates with seeds and episodes random" in rep.markdown


def test_suite_split_by_what_the_expert_solves():
    """The suite apart where the MPC lands >= 0.9 (measured in the run)."""
    from pimpcs.analysis.report import suite_split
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
    df, outcomes = _paired_sweep()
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
    df, outcomes = _paired_sweep()
    df["controller"] = df.controller.replace({"1": "1w"})
    v = verdicts(df)
    by = {x["claim"][:2]: x for x in v}
    assert by["1."]["comparisons"] == 0 and by["5."]["comparisons"] == 2  # success, safe
    assert [c.control for c in by["5."]["tests"]] == ["1w", "1w"]
    t = summarise(df, "", outcomes)
    assert t[t.controller == "1w"].losses.iloc[0].startswith("control: L1 Jacobian")
    rep = write_report(df, outcomes, {}, tmp_path)
    assert "| 1w | control: L1 Jacobian-weighted" in rep.markdown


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
    scen = pd.DataFrame([
        {"scenario": "wind", "controller": "1", "success_rate": 0.5, "success_rate_ci95": 0.1,
         "safe_rate": 1.0, "safe_rate_ci95": 0.0},
        {"scenario": "wind", "controller": "mpc", "success_rate": 1.0, "safe_rate": 1.0},
    ])  # fmt: skip
    lines = scenario_matrix(scen, {"wind": "held-out"})
    assert lines[0] == "| scenario | No. 1 | mpc |"
    assert lines[2] == "| wind (held-out) | 0.50 ± 0.10 / 1.00 ± 0.00 | 1.00 / 1.00 |"
