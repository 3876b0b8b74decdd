"""Dose-response of one loss term's weight, from the runs of a sweep (part of the report).

The runs of a dose-response sweep carry the tags ``dose_factor`` (the weight's name, e.g.
``w4``) and ``dose_weight`` (its value as a string, e.g. ``100.0``; ``0``: the term off), and
possibly ``loss_forms`` (``acting``, ``paper``). :func:`dose_table` gives per factor, loss forms,
controller and weight the mean over seeds (runs) of the test split's ``success_rate`` and
``safe_rate`` (nominal scenario) and ``suite_success_rate`` and ``suite_safe_rate`` (the mean
over the scenario suite, where the controllers differ: nominal is at the ceiling for most) with
the half-width of the 95% t interval over seeds; :func:`plot_dose` draws them
against the weight on a log axis, weight 0 as a separate marker at the left ("off").

Where the runs carry the proof stage's metrics (``verify.enabled=true``,
:mod:`pimpcs.runs.proof`), the table gains :data:`FORMAL`: the proved region of attraction's
share of D and its level, mean over seeds with the 95% t half-width over seeds (one proof per
run: the seeds are the only random factor), and the plot a panel of the proved share.

The intervals: where every run of a point logged its per-episode outcomes (``outcomes.json``),
the 95% interval of the rate with the seeds and the test episodes both random
(:func:`pimpcs.analysis.inference.rate`); otherwise the t interval over the seeds' rates, which
holds the episodes fixed (the ``ci`` column says which).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from pimpcs.analysis import inference
from pimpcs.analysis.outcome_tables import EpisodeMismatch, outcome_tables
from pimpcs.analysis.paired import OUTCOMES, ci95

RATES = {  # the test split's headline rates: the nominal scenario, then the whole suite's mean
    "success_rate": "nominal success",
    "safe_rate": "nominal safe",
    "suite_success_rate": "suite success",
    "suite_safe_rate": "suite safe",
}
# rate -> (the scenarios it averages, None: every one; the outcomes.json field)
OUTCOME_OF = {
    "success_rate": (["nominal"], "success"),
    "safe_rate": (["nominal"], "safe"),
    "suite_success_rate": (None, "success"),
    "suite_safe_rate": (None, "safe"),
}
RANDOM, OVER_SEEDS = "seeds and episodes random", "t over seeds"  # the ci column's values
# The formal columns (the run's verify stage), shown where a run has them; their intervals are
# always t over seeds (one proof per run), whatever ``ci`` says of the rates. The level is in
# the units of each run's own V (its P), the share of D comparable across runs.
FORMAL = {"verify/fraction_of_D": "proved (share of D)", "verify/level": "proved level"}
KEYS = ["dose_factor", "loss_forms", "controller"]  # one line per value of these
# what a weight is chosen on: the validation split's suite mean (the tuning study's objective),
# never a test figure
VAL = "val/success_rate"


def has_dose(df: pd.DataFrame) -> bool:
    """Whether some run carries the ``dose_weight`` tag."""
    return "dose_weight" in df and df["dose_weight"].notna().any()


def formal_metrics(df: pd.DataFrame) -> list[str]:
    """The :data:`FORMAL` metrics some row of ``df`` has (runs or a dose table)."""
    return [m for m in FORMAL if m in df and df[m].notna().any()]


def rate_interval(
    runs: list[str], metric: str, outcomes: dict | None, scenarios: list[str] | None = None
) -> tuple[float, float] | None:
    """The mean and 95% half-width of ``metric`` (a key of :data:`OUTCOME_OF`; ``scenarios``:
    others than its own) over the runs ``runs`` with seeds and episodes random, from their
    ``outcomes.json``; None where a run has none or the runs' episodes cannot be laid side by
    side (neither the same for all nor each run its own)."""
    got = [(outcomes or {}).get(r) for r in runs]
    if not got or any(o is None for o in got):
        return None
    own, field = OUTCOME_OF[metric]
    scenarios = scenarios or own or sorted(got[0]["scenarios"])
    try:
        tabs, _, shared = outcome_tables(got, got, scenarios, field)
    except EpisodeMismatch:
        return None
    r = inference.rate(tabs, shared_episodes=shared)
    half = r.se * float(stats.t.ppf(0.975, r.df)) if r.df >= 1 else math.nan
    return r.estimate, half


def dose_table(df: pd.DataFrame, outcomes: dict | None = None) -> pd.DataFrame:
    """Per ``KEYS`` and weight (ascending), over the FINISHED runs tagged ``dose_weight``:
    ``n_seeds`` and each rate's mean and 95% half-width (``<rate>_ci95``): seeds and episodes
    random where every run has ``outcomes`` (:func:`rate_interval`), else the t interval over
    seeds; ``ci`` says which (one value where every rate of the point agrees). Where runs have
    them, each :data:`FORMAL` metric's mean and t half-width over the seeds that logged it
    (one proof per run: the seeds the only random factor, whatever ``ci`` says)."""
    ok = df[df["dose_weight"].notna()]
    ok = ok[ok["status"] == "FINISHED"] if "status" in ok else ok
    formal = formal_metrics(ok)
    ok = ok.assign(
        weight=ok["dose_weight"].astype(float),
        **{k: ok[k].fillna("").astype(str) if k in ok else "" for k in KEYS},
    )
    rows = []
    for key, g in ok.groupby([*KEYS, "weight"], sort=True):
        row = dict(zip([*KEYS, "weight"], key)) | {"n_seeds": len(g)}
        kinds = set()
        for m in RATES:
            crossed = (
                rate_interval(list(g.run_id), m, outcomes) if "run_id" in g and m in g else None
            )
            if crossed is None:
                row[m], row[m + "_ci95"] = ci95(g[m].to_numpy(float) if m in g else np.array([]))
            else:
                row[m], row[m + "_ci95"] = crossed
            kinds.add(OVER_SEEDS if crossed is None else RANDOM)
        row["ci"] = kinds.pop() if len(kinds) == 1 else "mixed"
        for m in formal:  # over seeds: one proof per run
            row[m], row[m + "_ci95"] = ci95(g[m].to_numpy(float))
        row["val_success_rate"] = ci95(g[VAL].to_numpy(float) if VAL in g else np.array([]))[0]
        rows.append(row)
    cols = [*KEYS, "weight", "n_seeds"]
    cols += [f"{m}{s}" for m in [*RATES, *formal] for s in ("", "_ci95")]
    return pd.DataFrame(rows, columns=[*cols, "val_success_rate", "ci"])


def chosen_on_validation(t: pd.DataFrame) -> pd.DataFrame:
    """Per ``KEYS`` value, the row of the weight with the highest mean ``val/success_rate``
    (ties: the smallest weight, the least intervention); groups without validation figures are
    left out. What the test split says at that weight is then a figure nobody selected on."""
    ok = t[t.val_success_rate.notna()]
    rows = [
        g.sort_values("weight").loc[lambda x: x.val_success_rate == x.val_success_rate.max()]
        .iloc[0]
        for _, g in ok.groupby(KEYS, sort=True)
    ]  # fmt: skip
    return pd.DataFrame(rows, columns=t.columns).reset_index(drop=True)


def _label(key: tuple[str, str, str], many_controllers: bool) -> str:
    factor, forms, controller = key
    name = f"{forms} forms" if forms else factor
    return name + (f", no{controller}" if many_controllers else "")


def _panel(ax, groups: list, m: str, x_off: float, many: bool) -> None:
    """The column ``m`` of each ``KEYS`` group against the weight: points with their 95%
    half-width and a band, side by side; weight 0 as an open marker at ``x_off``."""
    for i, (key, g) in enumerate(groups):
        dodge = 10 ** (0.04 * (i - (len(groups) - 1) / 2))  # lines side by side, not on top
        color, half = f"C{i}", np.nan_to_num(g[m + "_ci95"].to_numpy(float))
        on, y = (g.weight > 0).to_numpy(), g[m].to_numpy(float)
        x = g.weight.to_numpy(float)[on] * dodge
        ax.errorbar(
            x, y[on], yerr=half[on], fmt="o-", color=color, capsize=2, elinewidth=0.8,
            label=_label(key, many),
        )  # fmt: skip
        lo, hi = np.clip(y - half, 0, 1), np.clip(y + half, 0, 1)
        ax.fill_between(x, lo[on], hi[on], color=color, alpha=0.15, lw=0)
        if (~on).any():
            ax.errorbar(
                np.full((~on).sum(), x_off * dodge), y[~on], yerr=half[~on], fmt="s",
                color=color, mfc="white", capsize=3,
            )  # fmt: skip


def plot_dose(t: pd.DataFrame, path: Path) -> Path:
    """Success and safe rate against the weight (log axis), one line per ``KEYS`` value with a
    95% CI band; weight 0 drawn at the left as a separate open marker labelled "off". Where
    the table has ``verify/fraction_of_D``, a panel of the proved share of D (t over seeds)."""
    # matplotlib is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos = np.unique(t.weight[t.weight > 0])
    x_off = pos[0] / 10**1.5 if len(pos) else 1.0
    many = t.controller.nunique() > 1
    how = "seeds and episodes random" if (t.ci == RANDOM).all() else "over seeds"
    shown = [m for m in RATES if t[m].notna().any()] or list(RATES)
    panels = {m: (f"{RATES[m]} (test split)", f"rate (mean, 95% CI: {how})") for m in shown}
    if "verify/fraction_of_D" in formal_metrics(t):
        panels["verify/fraction_of_D"] = (
            "proved share of D (verify stage)",
            "share of D (mean, 95% CI: t over seeds)",
        )
    rows = math.ceil(len(panels) / 2)
    fig, axes = plt.subplots(rows, 2, figsize=(9.5, 3.6 * rows), sharey=True, squeeze=False)
    axes = axes.ravel()
    groups = list(t.groupby(KEYS, sort=True))
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    factors = ", ".join(sorted(set(t.dose_factor) - {""})) or "weight"
    for k, (ax, (m, (title, ylabel))) in enumerate(zip(axes, panels.items())):
        _panel(ax, groups, m, x_off, many)
        ax.set_xscale("log")
        if len(pos):
            ax.axvline(x_off * 10**0.75, color="0.7", ls=":", lw=1)
        ticks = [x_off, *pos] if (t.weight == 0).any() else list(pos)
        ax.set_xticks(ticks, ["off" if x == x_off else f"{x:g}" for x in ticks])
        ax.minorticks_off()
        ax.set_xlabel(f"{factors} (log scale; off: the term's weight 0)")
        ax.set_title(title)
        ax.set_ylim(-0.03, 1.03)
        if k % 2 == 0:
            ax.set_ylabel(ylabel)
    axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write(df: pd.DataFrame, csv: Path, png: Path, outcomes: dict | None = None) -> pd.DataFrame:
    """``dose_response.csv`` and ``dose_response.png`` of the runs ``df`` (their ``outcomes``
    where logged); returns the table."""
    t = dose_table(df, outcomes)
    t.to_csv(csv, index=False)
    plot_dose(t, png)
    return t


def _cell(m: float, h: float, spec: str = ".2f") -> str:
    if math.isnan(m):
        return "n/a"
    return f"{m:{spec}} ± {h:{spec}}" if not math.isnan(h) else f"{m:{spec}} ± n/a (1 seed)"


FORMAT = {"verify/fraction_of_D": ".2f", "verify/level": ".3g"}  # the formal cells' format


def _formal_lines(t: pd.DataFrame) -> list[str]:
    """What the formal columns are, where the table has them."""
    formal = formal_metrics(t)
    if not formal:
        return []
    names = " and ".join(f"*{FORMAL[m]}* (`{m}`)" for m in formal)
    return [
        "",
        f"{names}: the run's proof stage (`verify.enabled=true`), mean ± 95% CI, t over "
        "seeds: one proof per run, so the seeds are the only random factor; a run that proved "
        "nothing counts as 0. The level is in the units of each run's own V (its P); the "
        "share of D compares across weights.",
    ]


def _how(t: pd.DataFrame) -> str:
    """How the dose table's intervals were computed, in words."""
    ci = t["ci"] if "ci" in t else pd.Series([OVER_SEEDS] * len(t))
    random = (
        f"seeds and episodes random ({inference.MOMENTS}, from the runs' per-episode `{OUTCOMES}`)"
    )
    if (ci == RANDOM).all():
        return random
    if (ci == OVER_SEEDS).all():
        return f"t over seeds (the runs logged no per-episode `{OUTCOMES}`: the episodes fixed)"
    return f"{random} where every run of a point logged them, else t over seeds (`ci` column)"


def section(t: pd.DataFrame, h: str = "##") -> list[str]:
    """The dose-response table as markdown lines (heading level ``h``)."""
    formal = formal_metrics(t)
    head = ["factor", "loss forms", "controller", "weight", "seeds", *RATES.values()]
    head += [*(FORMAL[m] for m in formal), "val success (suite)"]
    md = [
        f"{h} Dose-response",
        "",
        "Success and safe rate on the test split (the nominal scenario, and the mean over the "
        "scenario suite) against the loss term's weight, mean ± 95% CI, two-sided: "
        + _how(t)
        + "; weight 0: the term off (`dose_response.png`, `dose_response.csv`).",
        *_formal_lines(t),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for _, r in t.iterrows():
        cells = [r.dose_factor, r.loss_forms or "-", r.controller or "-"]
        cells += ["off" if r.weight == 0 else f"{r.weight:g}", str(r.n_seeds)]
        cells += [_cell(r[m], r[m + "_ci95"]) for m in RATES]
        cells += [_cell(r[m], r[m + "_ci95"], FORMAT[m]) for m in formal]
        v = r.val_success_rate
        cells += ["n/a" if math.isnan(v) else f"{v:.3f}"]
        md.append("| " + " | ".join(cells) + " |")
    for _, r in chosen_on_validation(t).iterrows():
        w = "off" if r.weight == 0 else f"{r.weight:g}"
        md += [
            "",
            f"Chosen on the validation split (`{VAL}`, the suite's mean; ties: the smaller "
            f"weight): {r.dose_factor} = {w} for {r.loss_forms or '-'} forms, "
            f"{'no' + r.controller if r.controller else '-'} "
            f"(validation {r.val_success_rate:.3f}); the test split at "
            f"that weight: suite success {_cell(r.suite_success_rate, r.suite_success_rate_ci95)}"
            f", suite safe {_cell(r.suite_safe_rate, r.suite_safe_rate_ci95)}"
            + "".join(f", {FORMAL[m]} {_cell(r[m], r[m + '_ci95'], FORMAT[m])}" for m in formal)
            + ".",
        ]
    return [*md, ""]
