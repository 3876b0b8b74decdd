"""Report formatting on hand-made run tables (no MLflow)."""

import json
import math

import numpy as np
import pandas as pd
import pytest

from pimpcs.experiments.report import (
    PAPER,
    _fmt,
    load_outcomes,
    markdown_table,
    scenario_tables,
    summarise,
    verdict_sets,
    verdicts,
)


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
        "success_rate No.2 - No.1 = +0.1 n/a; Welch (unpaired) (no seed tags): p=n/a, "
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
                "val/wind/success_rate": 0.1,
                "all/success_rate": 0.3,
            },
            {
                "controller": "1",
                "status": "FINISHED",
                "wind/success_rate": 0.7,
                "wind/safe_rate": 1.0,
                "val/wind/success_rate": 0.1,
                "all/success_rate": 0.3,
            },
        ]
    )
    base = {"mpc": {"wind": {"success_rate": 1.0, "safe_rate": 1.0, "cost_ratio": 1.0}}}
    md, t = scenario_tables(df, base)
    assert "### wind" in md and "### val" not in md and "### all" not in md
    assert "| No. 1 | 2 | 0.60 ± 1.27 | 1.00 ± 0.00 |" in md
    assert "| mpc (baseline) | - | 1.00 | 1.00 | 1.000 | n/a | n/a |" in md
    assert list(t.controller) == ["1", "mpc"]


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
    """No. 1 and 2 over 2 seeds on the same 10 episodes; No. 2 lands 4 more per seed and
    loses 1 (n10 = 8, n01 = 2 over the seeds), equal safe outcomes."""
    b = [1, 1, 1, 1, 1, 0, 0, 0, 0, 0]
    a = [0, 1, 1, 1, 1, 1, 1, 1, 1, 0]
    rows, outcomes = [], {}
    for seed in ("0", "1"):
        for c, x, key in (("1", b, keys[0]), ("2", a, keys[1])):
            rid = f"r{c}{seed}"
            rows.append(
                {
                    "run_id": rid,
                    "controller": c,
                    "seed": seed,
                    "status": "FINISHED",
                    "success_rate": np.mean(x),
                    "safe_rate": 1.0,
                    "all/success_rate": np.mean(x) / 2 + 0.5,
                    "tracking_error": 0.1 if c == "1" else 0.05 + 0.01 * int(seed),
                }
            )
            outcomes[rid] = _outcome(key, x, [1] * 10)
    return pd.DataFrame(rows), outcomes


def test_verdicts_pair_episodes_with_mcnemar_and_holm():
    df, outcomes = _paired_sweep()
    v, v_all = verdict_sets(df, ["", "all/"], outcomes)
    (c,) = v[0]["tests"]  # claim 1 with No. 1 and 2 only: success No. 2 - No. 1
    assert c.test == "McNemar exact" and (c.n10, c.n01, c.n_pairs, c.n_seeds) == (8, 2, 20, 2)
    assert c.effect == pytest.approx(0.3)
    # 2 * sum_{k >= 8} C(10, k) / 2^10 = 2 * 56 / 1024
    assert c.p == pytest.approx(112 / 1024)
    # the family is the whole report: nominal and all/ (the same 8 and 2 discordant episodes:
    # both controllers land every wind episode), two p-values of 112/1024; Holm: 2 p each
    assert c.p_holm == pytest.approx(224 / 1024)
    (c_all,) = v_all[0]["tests"]
    assert (c_all.n10, c_all.n01, c_all.n_pairs) == (8, 2, 40)
    assert c_all.effect == pytest.approx(0.15) and c_all.p_holm == pytest.approx(224 / 1024)
    assert v[0]["verdict"] == "not supported"  # p_holm 0.22: not significant
    line = v[0]["evidence"][0]
    assert line.startswith("success_rate No.2 - No.1 = +0.3 [")
    assert "McNemar exact: p=0.11, Holm p=0.22, MDE " in line
    assert "20 paired episodes, 2 seeds (n10=8, n01=2" in line
    # alone, the nominal verdicts are their own family: Holm p = raw p
    assert verdicts(df, "", outcomes)[0]["tests"][0].p_holm == pytest.approx(112 / 1024)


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
    # Welch's p on the per-seed rates: equal rates within a controller, se 0, p 0
    assert c.effect == pytest.approx(0.3) and c.n_pairs == 0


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
        row = next(r for r in md.splitlines() if r.startswith(f"| {c} |"))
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
