"""Table I's frames (:mod:`pimpcs.analysis.summaries`) as the report's markdown tables:
Table I itself (:func:`markdown_table`), the suite split by what the expert solves
(:func:`split_markdown`) and one table per scenario (:func:`scenario_tables`), each value
``mean ± half-width`` (:func:`fmt_interval`)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from pimpcs.analysis import distribution, dose
from pimpcs.analysis.paired import ci95
from pimpcs.analysis.summaries import (
    FORMAL,
    METRICS,
    RATE_METRICS,
    SCENARIO_COLUMNS,
    SPLIT_COLUMNS,
    scenario_names,
)
from pimpcs.analysis.table_i import controller_label
from pimpcs.analysis.verdicts import SCOPE_NAMES
from pimpcs.simulation.metrics import EXPERT_SOLVED, SUITE_SPLITS

LABELS = {
    "success_rate": "Suc.",
    "safe_rate": "Safe",
    "landing_time": "Time",
    "tracking_error": "Tracking",
}
HIGHER_IS_BETTER = {
    "success_rate": True,
    "safe_rate": True,
    "landing_time": False,
    "tracking_error": False,
}


def row_label(c) -> str:
    """A controller's name in the report: a row's ``no7``, any other tag as it is."""
    return controller_label(c) if str(c)[:1].isdigit() else str(c)


def fmt_interval(m: float, h: float, prec: int) -> str:
    """``mean ± half-width``; a single seed has no interval: ``mean ± n/a (1 seed)``."""
    if math.isnan(m):
        return "n/a"
    return f"{m:.{prec}f} ± {h:.{prec}f}" if not math.isnan(h) else f"{m:.{prec}f} ± n/a (1 seed)"


def markdown_table(t: pd.DataFrame, paper: bool) -> str:
    prec = {"success_rate": 2, "safe_rate": 2, "landing_time": 2, "tracking_error": 4}
    best = {}
    for m in METRICS:
        v = t[m].to_numpy(float)
        if np.all(np.isnan(v)):
            continue
        best[m] = np.nanmax(v) if HIGHER_IS_BETTER[m] else np.nanmin(v)
    head = ["No.", "Losses", "Aux.", "seeds"]
    for m in METRICS:
        head += [LABELS[m]] + ([f"{LABELS[m]} (paper)"] if paper else [])
    formal = [m for m in FORMAL if m in t and not t[m].isna().all()]
    head += [FORMAL[m] for m in formal]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in t.iterrows():
        cells = [
            row_label(r.controller),
            r.losses,
            r.aux,
            f"{r.n_seeds}" + (f" ({r.n_failed} failed)" if r.n_failed else ""),
        ]
        for m in METRICS:
            s = fmt_interval(r[m], r[m + "_ci95"], prec[m])
            if m in best and not math.isnan(r[m]) and np.isclose(r[m], best[m]):
                s = f"**{s}**"
            cells.append(s)
            if paper:
                pv = r.get("paper_" + m, math.nan)
                cells.append(
                    "" if pv is None or (isinstance(pv, float) and math.isnan(pv)) else f"{pv:g}"
                )
        cells += [fmt_interval(r[m], r[m + "_ci95"], 2) for m in formal]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def scenario_tables(df: pd.DataFrame, base: dict, heading: str = "###") -> tuple[str, pd.DataFrame]:
    """One table per scenario (test split, heading level ``heading``): controllers (mean ± CI
    over seeds), then baselines."""
    ok = df[df.status == "FINISHED"]
    prec = {"success_rate": 2, "safe_rate": 2}
    md, rows = [], []
    trained = list(ok.trained_on) if "trained_on" in ok else []
    dist = distribution.scenario_labels(trained, scenario_names(df))
    for sc in scenario_names(df):
        head = ["controller", "seeds", *SCENARIO_COLUMNS]
        title = f"{heading} {sc}" + (f" ({dist[sc]})" if sc in dist else "")
        md += [title, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        ctrls = sorted(ok.controller.dropna().unique(), key=lambda v: (not v.isdigit(), v.zfill(3)))
        for c in ctrls:
            sub = ok[ok.controller == c]
            cells, row = [row_label(c), str(len(sub))], {"scenario": sc}
            row |= {"controller": c, "n_seeds": len(sub)}
            for m in SCENARIO_COLUMNS:
                col = f"{sc}/{m}"
                vals = sub[col].to_numpy(float) if col in sub else np.array([])
                mean, h = ci95(vals)
                row[m], row[m + "_ci95"] = mean, h
                cells.append(fmt_interval(mean, h, prec.get(m, 3)))
            rows.append(row | {"distribution": dist.get(sc, "")})
            md.append("| " + " | ".join(cells) + " |")
        for b, per in base.items():
            mm = per.get(sc, {})
            cells = [f"{b} (baseline)", "-"]
            for m in SCENARIO_COLUMNS:
                v = mm.get(m, math.nan)
                cells.append("n/a" if math.isnan(v) else f"{v:.{prec.get(m, 3)}f}")
            rows.append(
                {"scenario": sc, "controller": b, **{m: mm.get(m) for m in SCENARIO_COLUMNS}}
            )
            md.append("| " + " | ".join(cells) + " |")
        md.append("")
    return "\n".join(md), pd.DataFrame(rows)


def split_markdown(t: pd.DataFrame) -> list[str]:
    """:func:`suite_split` as a markdown table and a line naming each part's scenarios."""
    if t.empty:
        return []
    head = ["No.", "seeds"]
    for p in SPLIT_COLUMNS:
        for m in RATE_METRICS:
            head.append(f"{SCOPE_NAMES[p]}: {LABELS[m]}")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in t.iterrows():
        cells = [row_label(r.controller), str(r.n_seeds)]
        for p in SPLIT_COLUMNS:
            for m in RATE_METRICS:
                k = f"{p.rstrip('_')}/{m}"
                cells.append(fmt_interval(r[k], r[k + "_ci95"], 2))
        lines.append("| " + " | ".join(cells) + " |")
    parts = {p: sorted(set(t[p].dropna())) for p in SUITE_SPLITS if p in t}
    names = "; ".join(
        f"{SCOPE_NAMES[p]}: " + (", ".join(f"`{x or '(none)'}`" for x in v) or "n/a")
        for p, v in parts.items()
    )
    return [
        *lines,
        "",
        f"The split is the runs' own: a scenario is expert-solved where the MPC lands >= "
        f"{EXPERT_SOLVED:g} of the same test episodes (`mpc/<scenario>/success_rate` of the run), "
        f"else beyond the expert. Scenarios: {names}. Intervals: "
        + (
            "seeds and episodes random."
            if len(t) and (t.rate_ci == dose.RANDOM).all()
            else "seeds and episodes random where every run of a controller has per-episode "
            "outcomes with one split (`rate_ci` in `suite_split.csv`), else t over seeds."
        ),
    ]
