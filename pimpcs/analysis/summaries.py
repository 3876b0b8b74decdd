"""Table I's numbers from the runs' frame (:func:`~pimpcs.analysis.sweep_records.load_runs`):
per controller the mean and 95% half-width of each metric over its seeds (:func:`summarise`),
of the suite split by what the expert solves (:func:`suite_split`), and the scenarios the runs
were benchmarked on (:func:`scenario_names`). Rates are intervals with seeds and episodes
random where every run has per-episode outcomes (:func:`pimpcs.analysis.dose.rate_interval`),
else t over the seeds."""

from __future__ import annotations

import numpy as np
import pandas as pd

from pimpcs.analysis import dose
from pimpcs.analysis.paired import ci95
from pimpcs.analysis.table_i import CONTROLS, LOSSES, PAPER
from pimpcs.analysis.verdicts import SplitMismatch, column, split_scenarios
from pimpcs.simulation.metrics import SUITE_SPLITS

METRICS = ("success_rate", "safe_rate", "landing_time", "tracking_error")
RATE_METRICS = ("success_rate", "safe_rate")
# The formal columns (the run's verify stage, pimpcs.runs.proof): the proved region of
# attraction's share of D and whether a level was proved at all; shown where a run has them
FORMAL = {"verify/fraction_of_D": "Proved (D)", "verify/proved": "Proved runs"}


def summarise(df: pd.DataFrame, prefix: str = "", outcomes: dict | None = None) -> pd.DataFrame:
    """Per controller the mean and 95% half-width (``<metric>_ci95``) of each metric over its
    FINISHED runs: the rates of the nominal (``prefix`` ""), or ``ood/``, scenario with seeds
    and episodes random where every run has ``outcomes`` (``rate_ci``: which), else t over
    seeds."""
    ok = df[df.status == "FINISHED"]
    scen = {"": "nominal", "ood/": "ood"}.get(prefix)
    out = []
    for c in sorted(df.controller.dropna().unique(), key=lambda v: (not v.isdigit(), v.zfill(3))):
        sub = ok[ok.controller == c]
        row = {
            "controller": c,
            "losses": LOSSES.get(int(c), "") if c.isdigit() else CONTROLS.get(c, c),
            "aux": "Yes" if c.isdigit() and int(c) >= 6 else "",
            "n_seeds": len(sub),
            "n_failed": int((df[df.controller == c].status != "FINISHED").sum()),
        }
        row["rate_ci"] = dose.OVER_SEEDS
        for m in METRICS:
            col = prefix + m
            vals = sub[col].to_numpy(float) if col in sub else np.array([])
            row[m], row[m + "_ci95"] = ci95(vals)
            if m in RATE_METRICS and scen and col in sub and "run_id" in sub and len(sub):
                crossed = dose.rate_interval(list(sub.run_id), m, outcomes, [scen])
                if crossed is not None:
                    row[m], row[m + "_ci95"] = crossed
                    row["rate_ci"] = dose.RANDOM
            if c.isdigit() and int(c) in PAPER and not prefix:
                row["paper_" + m] = PAPER[int(c)][METRICS.index(m)]
        for m in FORMAL if not prefix else ():  # over seeds: one proof per run
            vals = sub[m].to_numpy(float) if m in sub else np.array([])
            row[m], row[m + "_ci95"] = ci95(vals)
        out.append(row)
    return pd.DataFrame(out)


SCENARIO_COLUMNS = ("success_rate", "safe_rate", "cost_ratio", "max_violation", "final_error")


def scenario_names(df: pd.DataFrame) -> list[str]:
    """Scenarios the runs were benchmarked on, from their ``<scenario>/success_rate`` metrics."""
    return [
        c.split("/")[0]
        for c in df.columns
        if c.endswith("/success_rate") and c.count("/") == 1 and not c.startswith("val/")
    ]


SPLIT_COLUMNS = ("suite_", *SUITE_SPLITS)  # the suite table's scopes, in its column order


def suite_split(df: pd.DataFrame, outcomes: dict | None = None) -> pd.DataFrame:
    """Per controller its suite success and safe rate over every scenario, over the scenarios
    the expert solves and beyond the expert (:func:`~pimpcs.simulation.metrics.expert_split`,
    from the runs' own MPC on the same test episodes): mean and 95% half-width, seeds and
    episodes random where every run has ``outcomes`` with one split (``rate_ci``), else t over
    the seeds' logged values; ``expert_solved`` / ``beyond_expert``: the scenarios of each part
    (where the runs agree)."""
    ok = df[df.status == "FINISHED"]
    out = []
    for c in sorted(df.controller.dropna().unique(), key=lambda v: (not v.isdigit(), v.zfill(3))):
        sub = ok[ok.controller == c]
        row: dict = {"controller": c, "n_seeds": len(sub), "rate_ci": dose.OVER_SEEDS}
        outs = [(outcomes or {}).get(r) for r in sub.run_id] if "run_id" in sub else []
        have = bool(outs) and all(o is not None for o in outs)
        for part in SUITE_SPLITS:
            try:
                row[part] = ",".join(split_scenarios(part, outs)) if have else ""
            except SplitMismatch:
                row[part] = "(the runs differ)"
        for p in SPLIT_COLUMNS:
            for m in RATE_METRICS:
                col = column(p, m)
                key = f"{p.rstrip('_')}/{m}"
                vals = sub[col].to_numpy(float) if col in sub else np.array([])
                row[key], row[key + "_ci95"] = ci95(vals)
                if have and col in sub:
                    try:
                        scen = sorted(outs[0]["scenarios"]) if p == "suite_" else (
                            split_scenarios(p, outs))  # fmt: skip
                    except SplitMismatch:
                        continue
                    crossed = dose.rate_interval(list(sub.run_id), m, outcomes, scen)
                    if crossed is not None:
                        row[key], row[key + "_ci95"] = crossed
                        row["rate_ci"] = dose.RANDOM
        out.append(row)
    return pd.DataFrame(out)
