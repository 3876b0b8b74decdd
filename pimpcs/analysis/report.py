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

Its parts: the sweep read back from the store (:mod:`pimpcs.analysis.sweep_records`), Table I's
numbers (:mod:`pimpcs.analysis.summaries`) and their markdown
(:mod:`pimpcs.analysis.markdown_tables`), the verdicts (:mod:`pimpcs.analysis.verdicts`); here
the sections, the figure and the files.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pimpcs.analysis import distribution, dose
from pimpcs.analysis.markdown_tables import (
    markdown_table,
    row_label,
    scenario_tables,
    split_markdown,
)
from pimpcs.analysis.paired import OUTCOMES
from pimpcs.analysis.summaries import suite_split, summarise
from pimpcs.analysis.sweep_records import TAGS, load_baselines, load_outcomes, load_runs
from pimpcs.analysis.verdicts import (
    PREFIXES,
    comparison_rows,
    verdict_cells,
    verdict_legend,
    verdict_lines,
)
from pimpcs.simulation.metrics import SUITE_SPLITS
from pimpcs.util.outputs import atomic_write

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


@dataclass
class Report:
    table: pd.DataFrame
    ood: pd.DataFrame
    verdicts: list[dict]
    markdown: str
    files: list[Path] = field(default_factory=list)


def plot_rates(
    t: pd.DataFrame, path: Path, runs: pd.DataFrame | None = None, cell: str | None = None
) -> Path:
    """Success and safe rate per controller on the nominal scenario (test split): mean bars,
    95% CI, each seed as a dot, the paper's as x; the title names the scenario, the split and
    the cell, the legend sits outside the bars."""
    # matplotlib is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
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
    ax.set_xticks(x, [row_label(c) for c in t.controller])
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
    """The report of the runs ``df`` (:func:`~pimpcs.analysis.sweep_records.load_runs`) into
    ``out``: one Table I and its verdicts, or one per cell (:func:`split_cells`; Holm over all
    of them), and the dose-response where the runs carry its tags (:mod:`pimpcs.analysis.dose`)."""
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
