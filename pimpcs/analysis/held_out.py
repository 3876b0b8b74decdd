"""The held-out table of a sweep whose runs trained on different scenario sets (the robust
recipe's leave-one-family-out, ``+experiment=robust_lofo``): per training set (the runs'
``trained_on`` tag) and test scenario, the success and safe rates with each scenario labelled
in-distribution, same family or held-out (:mod:`pimpcs.analysis.distribution`).

The rates pool the group's runs' test episodes; the 95% interval is Clopper-Pearson over those
episodes, so it holds for the trained controllers at hand (one per seed), not over retraining:
with one seed per group it is exact for that controller on the scenario's episode
distribution; the seeds-and-episodes intervals of the report need several seeds.
"""

from __future__ import annotations

from typing import Any

import pandas as pd
from scipy.stats import binomtest

from pimpcs.analysis.distribution import FAMILIES, label, parse


def left_out(trained: tuple[str, ...], families: dict[str, tuple[str, ...]] = FAMILIES) -> str:
    """The families none of whose scenarios ``trained`` holds (``delay`` is never trained on
    by the recipe, so it is held out in every group and not named)."""
    gone = [f for f, scs in families.items() if f != "delay" and not set(scs) & set(trained)]
    return ", ".join(gone) or "none"


def _ci(k: int, n: int) -> tuple[float, float]:
    ci = binomtest(k, n).proportion_ci(0.95, method="exact")
    return float(ci.low), float(ci.high)


def held_out_rows(ok: pd.DataFrame, outcomes: dict[str, dict | None]) -> list[dict[str, Any]]:
    """One row per (training set, scenario): pooled success / safe counts, their intervals and
    the scenario's label. ``ok``: FINISHED runs with ``run_id`` and ``trained_on``."""
    rows = []
    for tag, g in ok.groupby("trained_on", sort=True):
        trained = parse(tag) or ()
        per: dict[str, dict[str, int]] = {}
        for rid in g.run_id:
            oc = outcomes.get(rid) or {}
            for sc, v in (oc.get("scenarios") or {}).items():
                d = per.setdefault(sc, {"n": 0, "success": 0, "safe": 0})
                d["n"] += int(v["n"])
                d["success"] += int(sum(v["success"]))
                d["safe"] += int(sum(v["safe"]))
        for sc, d in per.items():
            rows.append({
                "left_out": left_out(trained), "trained_on": tag, "runs": len(g), "scenario": sc,
                "label": label(sc, trained), **d,
                "success_ci": _ci(d["success"], d["n"]), "safe_ci": _ci(d["safe"], d["n"]),
            })  # fmt: skip
    return rows


def held_out_table(rows: list[dict[str, Any]]) -> list[str]:
    """Markdown: training sets down (named by the families they leave out), scenarios across,
    ``success / safe`` with the label and the success rate's 95% interval; held-out cells in
    bold."""
    if not rows:
        return []
    df = pd.DataFrame(rows)
    scen = list(dict.fromkeys(df.scenario))
    head = ["left out (runs)", *scen]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (lo, runs), g in df.groupby(["left_out", "runs"], sort=False):
        cells = []
        by = {r.scenario: r for r in g.itertuples()}
        for sc in scen:
            r = by.get(sc)
            if r is None:
                cells.append("")
                continue
            s = f"{r.success / r.n:.2f} / {r.safe / r.n:.2f}"
            ci = f"[{r.success_ci[0]:.2f}, {r.success_ci[1]:.2f}]"
            lab = f"**{s}** (held-out)" if r.label == "held-out" else f"{s} ({r.label})"
            cells.append(f"{lab} {ci}")
        out.append(f"| {lo} ({runs}) | " + " | ".join(cells) + " |")
    return out


def held_out_section(
    ok: pd.DataFrame, outcomes: dict[str, dict | None], heading: str = "###"
) -> list[str]:
    """The page's part for a sweep over training sets; [] where its runs share one set."""
    if "trained_on" not in ok or ok.trained_on.nunique() < 2:
        return []
    rows = held_out_rows(ok, outcomes)
    n = sorted({r["n"] for r in rows})
    return [
        f"{heading} Held-out perturbation families (test split)",
        "",
        "Each row is one training set, named by the perturbation families it leaves out; "
        "each cell the success / safe rate on that test scenario, pooled over the row's runs' "
        f"test episodes ({', '.join(map(str, n))} per cell), labelled by what the training "
        "saw; **bold**: held-out; in brackets the success rate's 95% Clopper-Pearson interval "
        "over the episodes (the trained controllers fixed: with one seed per row it holds for "
        "that controller, not for retraining the recipe): `pimpcs.analysis.held_out`.",
        "",
        *held_out_table(rows),
        "",
    ]


__all__ = ["held_out_rows", "held_out_section", "held_out_table", "left_out"]
