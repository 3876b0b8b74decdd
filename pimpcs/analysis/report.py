"""Table I regenerated from MLflow: mean and 95% CI over seeds, paper's values, paired verdicts.

    python -m pimpcs.report [--tracking-uri URI] [--experiment ablation] [--sweep-id ID]
                            [--out DIR] [--no-log] [--by cell]

The command line is :mod:`pimpcs.cli.report`. Reads the child runs of a sweep back from the
tracking store (a SQLite file or an ``http://`` tracking server), groups them by the
``controller`` tag and writes ``table_I.md``, ``table_I.csv``, ``table_I_ood.csv``,
``comparisons.csv`` and ``rates.png`` to ``--out``; unless ``--no-log``, the files are logged
to the sweep's parent run. Without ``--sweep-id`` the latest sweep of the experiment is used.
The verdicts test the training recipe, two-sided, with the seeds and the test episodes both
random (the runs' per-episode ``outcomes.json``; :mod:`pimpcs.analysis.inference`,
:mod:`pimpcs.analysis.paired`), Holm over every comparison of one Table I, the family named;
Table I's success and safe intervals are the same model's (t over seeds where the runs lack
the outcomes).

``--by cell``: the runs of one sweep may belong to different cells (the run tag ``cell``, e.g.
``n5`` in a data-efficiency study, ``w4=100`` in a dose-response): one Table I and its verdicts
per cell, as sections of ``table_I.md``, a ``cell`` column in the CSVs and ``rates_<cell>.png``;
without ``cell`` tags the report is the plain one. Runs tagged ``dose_factor`` and
``dose_weight`` also get ``dose_response.csv`` and ``dose_response.png``
(:mod:`pimpcs.analysis.dose`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pimpcs.analysis import distribution, dose
from pimpcs.analysis.aggregates import is_aggregate
from pimpcs.analysis.paired import OUTCOMES, ci95
from pimpcs.analysis.table_i import (
    CONTROLS,
    LOSSES,
    PAPER,
    controller_label,
    controller_number_of,
)
from pimpcs.analysis.verdicts import (
    PREFIXES,
    SCOPE_NAMES,
    SplitMismatch,
    column,
    comparison_rows,
    split_scenarios,
    verdict_cells,
    verdict_legend,
    verdict_lines,
)
from pimpcs.simulation.metrics import EXPERT_SOLVED, SUITE_SPLITS
from pimpcs.util.outputs import atomic_write

METRICS = ("success_rate", "safe_rate", "landing_time", "tracking_error")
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
TAGS = ("cell", "dose_factor", "dose_weight", "loss_forms", "l2_scaling", "trained_on", "held_out")
# the tables write_report writes into its folder (beside rates*.png and dose_response.*)
REPORT_TABLES = (
    "table_I.md",
    "table_I.csv",
    "table_I_ood.csv",
    "runs.csv",
    "scenarios.csv",
    "comparisons.csv",
    "suite_split.csv",
)
REPORT_FILES = (
    *REPORT_TABLES,
    "rates.png",
    "dose_response.csv",
    "dose_response.png",
)  # columns only where a run has them


def load_runs(
    uri: str, experiment: str, sweep_id: str | None = None, tags: tuple[str, ...] = TAGS
) -> tuple[pd.DataFrame, str, str | None]:
    """Child runs of the sweep as a frame (one row per run); returns (frame, sweep_id, parent).
    Besides the controller tags, each of ``tags`` a run carries is a column."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise SystemExit(f"pimpcs.analysis.report: no experiment {experiment!r} in {uri}")
    parents = client.search_runs(
        [exp.experiment_id],
        "tags.role = 'sweep_parent'",
        order_by=["attributes.start_time DESC"],
        max_results=1000,
    )
    if sweep_id is None:
        if not parents:
            raise SystemExit(f"pimpcs.analysis.report: no sweep found in experiment {experiment!r}")
        sweep_id = parents[0].data.tags["sweep_id"]
    parent = next((p.info.run_id for p in parents if p.data.tags.get("sweep_id") == sweep_id), None)
    runs = client.search_runs(
        [exp.experiment_id], f"tags.sweep_id = '{sweep_id}'", max_results=5000
    )
    rows, tag_names = [], set()
    for r in runs:
        if is_aggregate(r.data.tags):  # the sweep's parent: its means, not a controller's run
            continue
        tag_names |= {k for k in r.data.tags if not k.startswith(("mlflow.", "pimpcs.process"))}
        row = {
            "run_id": r.info.run_id,
            "status": r.info.status,
            # "no7" (older runs: "7") read as the row's number, the report's key
            "controller": controller_number_of(r.data.tags.get("controller")),
            "seed": r.data.tags.get("seed"),
            "loss_set": r.data.tags.get("loss_set"),
            "aux": r.data.tags.get("aux"),
        }
        row |= {k: r.data.tags[k] for k in tags if k in r.data.tags}
        row |= {k: v for k, v in r.data.metrics.items()}
        rows.append(row)
    df = pd.DataFrame(rows)
    if not rows:
        raise SystemExit(f"pimpcs.analysis.report: sweep {sweep_id} has no runs")
    df.attrs["tags"] = sorted(tag_names)  # every tag its runs carry (--by checks against them)
    return df, sweep_id, parent


def _label(c) -> str:
    """A controller's name in the report: a row's ``no7``, any other tag as it is."""
    return controller_label(c) if str(c).isdigit() else str(c)


@dataclass
class Report:
    table: pd.DataFrame
    ood: pd.DataFrame
    verdicts: list[dict]
    markdown: str
    files: list[Path] = field(default_factory=list)


def _fmt(m: float, h: float, prec: int) -> str:
    """``mean ± half-width``; a single seed has no interval: ``mean ± n/a (1 seed)``."""
    if math.isnan(m):
        return "n/a"
    return f"{m:.{prec}f} ± {h:.{prec}f}" if not math.isnan(h) else f"{m:.{prec}f} ± n/a (1 seed)"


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
            _label(r.controller),
            r.losses,
            r.aux,
            f"{r.n_seeds}" + (f" ({r.n_failed} failed)" if r.n_failed else ""),
        ]
        for m in METRICS:
            s = _fmt(r[m], r[m + "_ci95"], prec[m])
            if m in best and not math.isnan(r[m]) and np.isclose(r[m], best[m]):
                s = f"**{s}**"
            cells.append(s)
            if paper:
                pv = r.get("paper_" + m, math.nan)
                cells.append(
                    "" if pv is None or (isinstance(pv, float) and math.isnan(pv)) else f"{pv:g}"
                )
        cells += [_fmt(r[m], r[m + "_ci95"], 2) for m in formal]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def load_outcomes(uri: str, run_ids: list[str]) -> dict[str, dict | None]:
    """Each run's ``outcomes.json`` (None for a run that has none: logged before it existed)."""
    import json
    import os
    import tempfile
    from unittest import mock

    import mlflow

    client = mlflow.MlflowClient(uri)
    out: dict[str, dict | None] = {}
    quiet = {"MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}  # one bar per run otherwise
    with tempfile.TemporaryDirectory() as tmp, mock.patch.dict(os.environ, quiet):
        for rid in run_ids:
            if OUTCOMES not in {a.path for a in client.list_artifacts(rid)}:
                out[rid] = None
                continue
            out[rid] = json.loads(Path(client.download_artifacts(rid, OUTCOMES, tmp)).read_text())
    return out


def plot_rates(
    t: pd.DataFrame, path: Path, runs: pd.DataFrame | None = None, cell: str | None = None
) -> Path:
    """Success and safe rate per controller on the nominal scenario (test split): mean bars,
    95% CI, each seed as a dot, the paper's as x; the title names the scenario, the split and
    the cell, the legend sits outside the bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(t))
    fig, ax = plt.subplots(figsize=(9.5, 3.8))
    for k, (m, lab) in enumerate([("success_rate", "success"), ("safe_rate", "safe")]):
        ax.bar(
            x + (k - 0.5) * 0.38,
            t[m],
            0.38,
            yerr=np.nan_to_num(t[m + "_ci95"]),
            capsize=3,
            label=lab,
            alpha=0.8,
        )
        if runs is not None and m in runs:
            ok = runs[runs.status == "FINISHED"]
            for i, c in enumerate(t.controller):
                v = ok[ok.controller == c][m].to_numpy(float)
                ax.scatter(
                    np.full(len(v), i + (k - 0.5) * 0.38),
                    v,
                    s=10,
                    color="0.15",
                    zorder=4,
                    label="seeds" if (i, k) == (0, 0) else None,
                )
        if "paper_" + m in t:
            ax.scatter(
                x + (k - 0.5) * 0.38,
                t["paper_" + m],
                marker="x",
                color="k",
                zorder=3,
                label="paper" if k == 0 else None,
            )
    ax.set_xticks(x, [_label(c) for c in t.controller])
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("fraction of episodes (mean, 95% CI)")
    ax.set_title(
        "Table I: success and safe rates, nominal scenario, test split"
        + (f", cell {cell}" if cell else "")
        + " (dots: seeds; x: the paper's)",
        fontsize=10,
    )
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


SCENARIO_COLUMNS = ("success_rate", "safe_rate", "cost_ratio", "max_violation", "final_error")


def scenario_names(df: pd.DataFrame) -> list[str]:
    """Scenarios the runs were benchmarked on, from their ``<scenario>/success_rate`` metrics."""
    return [
        c.split("/")[0]
        for c in df.columns
        if c.endswith("/success_rate") and c.count("/") == 1 and not c.startswith("val/")
    ]


BASELINES = "baselines.json"  # the sweep parent's artifact: the baselines on the test split


def load_baselines(uri: str, parent: str | None) -> dict[str, dict[str, dict[str, float]]]:
    """``{baseline: {scenario: {metric: value}}}`` from the parent's artifact ``baselines.json``
    (older sweeps: its ``baseline/<baseline>/<scenario>/<metric>`` metrics)."""
    import json
    import tempfile

    import mlflow

    if parent is None:
        return {}
    client = mlflow.MlflowClient(uri)
    if BASELINES in {a.path for a in client.list_artifacts(parent)}:
        with tempfile.TemporaryDirectory() as tmp:
            return json.loads(Path(client.download_artifacts(parent, BASELINES, tmp)).read_text())
    out: dict[str, dict[str, dict[str, float]]] = {}
    for k, v in client.get_run(parent).data.metrics.items():
        parts = k.split("/")
        if len(parts) == 4 and parts[0] == "baseline":
            out.setdefault(parts[1], {}).setdefault(parts[2], {})[parts[3]] = v
    return out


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
            cells, row = [_label(c), str(len(sub))], {"scenario": sc}
            row |= {"controller": c, "n_seeds": len(sub)}
            for m in SCENARIO_COLUMNS:
                col = f"{sc}/{m}"
                vals = sub[col].to_numpy(float) if col in sub else np.array([])
                mean, h = ci95(vals)
                row[m], row[m + "_ci95"] = mean, h
                cells.append(_fmt(mean, h, prec.get(m, 3)))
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


def cell_key(cell: str) -> tuple:
    """Natural order of cell names: a trailing number sorts as a number (``n3`` < ``n10``,
    ``w4=0`` < ``w4=1e-3`` < ``w4=1``)."""
    m = re.fullmatch(r"(.*?)([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)", cell)
    return (m[1], float(m[2]), cell) if m else (cell, -math.inf, cell)


def split_cells(df: pd.DataFrame, by: str | None) -> list[tuple[str | None, pd.DataFrame]]:
    """The runs per value of the tag ``by`` (:func:`cell_key` order; a run without it: cell
    ``none``); one unnamed cell (None) where ``by`` is None or no run carries the tag."""
    if by is None or by not in df or df[by].isna().all():
        return [(None, df)]
    col = df[by].fillna("none").astype(str)
    return [(c, df[col == c]) for c in sorted(col.unique(), key=cell_key)]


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
        cells = [_label(r.controller), str(r.n_seeds)]
        for p in SPLIT_COLUMNS:
            for m in RATE_METRICS:
                k = f"{p.rstrip('_')}/{m}"
                cells.append(_fmt(r[k], r[k + "_ci95"], 2))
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


def _distribution_lines(df: pd.DataFrame) -> list[str]:
    """What the runs trained on (their ``trained_on`` tags) and what each heading's label
    means (:mod:`pimpcs.analysis.distribution`); nothing for runs without the tag."""
    if "trained_on" not in df or df.trained_on.isna().all():
        return []
    sets = sorted(set(df.trained_on.dropna().astype(str)))
    return [
        "Training data drawn under: " + "; ".join(f"`{s}`" for s in sets) + ". Each scenario's "
        f"heading says whether that was *{distribution.IN}* (its own definition), *"
        f"{distribution.FAMILY}* (another of its family, e.g. wind for gust) or *"
        f"{distribution.HELD_OUT}*; no test episode is a training episode in any case.",
        "",
    ]


def section(
    df: pd.DataFrame, v: list[dict], v_all: list[dict], base: dict, legend: list[str], h: str,
    outcomes: dict | None = None, v_split: list[list[dict]] | None = None,
) -> tuple[list[str], pd.DataFrame, pd.DataFrame, pd.DataFrame, pd.DataFrame]:  # fmt: skip
    """Table I of ``df`` (nominal, out of distribution, the suite split by what the expert
    solves, per scenario) and its verdicts as markdown lines (headings at level ``h``), with
    the nominal, OOD, scenario and suite-split (:func:`suite_split`) frames."""
    t, tood = summarise(df, "", outcomes), summarise(df, "ood/", outcomes)
    split = suite_split(df, outcomes)
    scen_md, scen = scenario_tables(df, base, h + "#")
    md = [
        markdown_table(t, paper=True),
        "",
        f"{h} Out of distribution (starts outside the convex hull of D)",
        "",
        markdown_table(tood, paper=False),
        "",
        f"{h} The suite, expert-solved and beyond the expert (test split)",
        "",
        *split_markdown(split),
        "",
        f"{h} Scenarios (test split; baselines: the MPC expert, a full-state LQR, no correction)",
        "",
        *_distribution_lines(df),
        scen_md,
        "",
        f"{h} The paper's conclusions",
        "",
        *legend,
        *([""] if legend else []),
        "On the nominal scenario (the paper's evaluation):",
        "",
        *verdict_lines(v),
        "",
        "On the whole suite (`suite_`: every scenario's episodes of each run):",
        "",
        *verdict_lines(v_all),
    ]
    for part, vs in zip(SUITE_SPLITS, v_split or []):
        what = {
            "expert_solved": "On the scenarios the expert solves (`suite_<rate>_expert_solved`: "
            "the MPC lands >= 0.9 of the episodes; the imitation question):",
            "beyond_expert": "Beyond the expert (`suite_<rate>_beyond_expert`: the scenarios "
            "where the MPC lands < 0.9; a surrogate that wins here departs from its expert):",
        }[part]
        md += ["", what, "", *(verdict_lines(vs) or ["- not tested (no run has this part)"])]
    return md, t, tood, scen, split


INTRO = (
    "Every number is from the **test split** (episodes never used for training, tuning or "
    "early stopping). Mean ± 95% CI: success and safe rates {how}; time and tracking t over "
    "seeds; best per column in bold; the paper's single-model values (its Table I) beside ours."
)


def _intro(df: pd.DataFrame, outcomes: dict) -> str:
    """INTRO with how Table I's rate intervals were computed."""
    t = summarise(df, "", outcomes)
    if len(t) and (t.rate_ci == dose.RANDOM).all():
        how = "with seeds and episodes random (from the runs' per-episode outcomes)"
    elif len(t) and (t.rate_ci == dose.RANDOM).any():
        how = (
            "with seeds and episodes random where every run of a controller logged per-episode "
            "outcomes (`rate_ci` in `table_I.csv`), else t over seeds"
        )
    else:
        how = f"t over seeds (no per-episode `{OUTCOMES}`: the episodes fixed)"
    return INTRO.format(how=how)


def _with_cell(f: pd.DataFrame, cell: str | None) -> pd.DataFrame:
    """``f`` with a first column ``cell`` (unchanged where there are no cells)."""
    if cell is None:
        return f
    f = f.copy()
    f.insert(0, "cell", cell)
    return f


def write_report(
    df: pd.DataFrame,
    outcomes: dict,
    base: dict,
    out: Path,
    title: str = "# Table I regenerated",
    by: str | None = None,
) -> Report:
    """The report of the runs ``df`` (:func:`load_runs`) into ``out``: one Table I and its
    verdicts, or one per cell (:func:`split_cells`; Holm over all of them), and the
    dose-response where the runs carry its tags (:mod:`pimpcs.analysis.dose`)."""
    out.mkdir(parents=True, exist_ok=True)
    cells = split_cells(df, by)
    sets = verdict_cells([g for _, g in cells], PREFIXES, outcomes, [c for c, _ in cells])
    named = cells[0][0] is not None
    legend = verdict_legend([x for cell in sets for s in cell for x in s], len(cells))
    md = [title, ""]
    if named:
        names = ", ".join(f"`{c}`" for c, _ in cells)
        md += [f"{_intro(df, outcomes)} One section per cell (run tag `{by}`): {names}.", ""]
        md += ["## How the verdicts are tested", "", *legend, ""]
    else:
        md += [f"{_intro(df, outcomes)} Nominal scenario:", ""]
    files = [out / "dose_response.csv", out / "dose_response.png"] if dose.has_dose(df) else []
    if files:
        md += dose.section(dose.write(df, files[0], files[1], outcomes), "##")
    frames: dict[str, list[pd.DataFrame]] = {k: [] for k in ("I", "ood", "scen", "comp", "split")}
    pngs, verdict_list = [], []
    for (name, g), (v, v_all, *v_split) in zip(cells, sets):
        if named:
            md += [f"## Cell `{name}` ({len(g)} runs)", "", "Nominal scenario:", ""]
        h = "###" if named else "##"
        lines, t, tood, scen, split = section(
            g, v, v_all, base, [] if named else legend, h, outcomes, v_split
        )
        md += lines + ([""] if named else [])
        frames["split"].append(_with_cell(split, name))
        for k, f in zip(frames, (t, tood, scen, comparison_rows(v, v_all, *v_split))):
            frames[k].append(_with_cell(f, name))
        png = "rates.png" if not named else f"rates_{re.sub(r'[^A-Za-z0-9._-]+', '_', name)}.png"
        pngs.append(plot_rates(t, out / png, g, name))
        verdict_list += [x | {"cell": name} for x in v] if named else v
    text = "\n".join(md) + "\n"
    t, tood, scen, comp, split = (pd.concat(frames[k], ignore_index=True) for k in frames)
    head = [out / n for n in REPORT_TABLES]
    atomic_write(head[0], text)  # each file whole or not at all (a crash mid-report)
    for f, path in zip((t, tood, df, scen, comp, split), head[1:]):
        atomic_write(path, f.to_csv(index=False))
    return Report(t, tood, verdict_list, text, head + pngs + files)


def build_report(
    uri: str,
    experiment: str,
    sweep_id: str | None,
    out: Path,
    by: str | None = None,
    strict_by: bool = False,
) -> Report:
    """The report of a sweep read back from MLflow (:func:`write_report`). With ``strict_by``
    (a user's explicit ``--by``) a tag that no run carries is an error, not one plain cell."""
    df, sweep_id, parent = load_runs(
        uri, experiment, sweep_id, TAGS + ((by,) if by and by not in TAGS else ())
    )
    if strict_by and by and (by not in df or df[by].isna().all()):
        raise SystemExit(
            f"pimpcs.analysis.report: --by={by!r} is invalid: no run of sweep {sweep_id} "
            f"carries the tag {by!r}; its runs' tags: {', '.join(df.attrs.get('tags', []))}"
        )
    outcomes = load_outcomes(uri, list(df.run_id)) if "run_id" in df else {}
    title = f"# Table I regenerated (sweep {sweep_id}, experiment {experiment})"
    return write_report(df, outcomes, load_baselines(uri, parent), out, title, by)
