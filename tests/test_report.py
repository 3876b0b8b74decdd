"""Report formatting on hand-made run tables (no MLflow)."""

import math

import numpy as np
import pandas as pd

from pimpcs.experiments.report import _fmt, scenario_tables, summarise, verdicts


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
    assert ev == ["success_rate No.2 - No.1 = +0.1 ± n/a (1 seed)"]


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
