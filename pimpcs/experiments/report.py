"""Table I regenerated from MLflow: mean and 95% CI over seeds, paper's values, paired verdicts.

    python -m pimpcs.report [--tracking-uri URI] [--experiment ablation] [--sweep-id ID]
                            [--out DIR] [--no-log]

Reads the child runs of a sweep back from the tracking store (a SQLite file or an
``http://`` tracking server), groups them by the ``controller`` tag and writes
``table_I.md``, ``table_I.csv``, ``table_I_ood.csv``, ``comparisons.csv`` and ``rates.png`` to
``--out``; unless ``--no-log``, the files are logged to the sweep's parent run. Without
``--sweep-id`` the latest sweep of the experiment is used. The verdicts pair the runs' test
episodes (their ``outcomes.json``; :mod:`pimpcs.experiments.paired`).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from pimpcs.experiments import paired
from pimpcs.experiments.paired import OUTCOMES, Comparison, EpisodeMismatch, with_holm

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
LOSSES = {
    1: "L1",
    2: "L1,L2",
    3: "L1,L2,L3,L4",
    4: "L1,L2,L3",
    5: "L1,L3",
    6: "L1,L2,L3~,L4~",
    7: "L1,L2,L3~",
    8: "L1,L3~",
}
PAPER = {  # Table I of the paper: success, safe, time, tracking
    1: (0.76, 0.90, 6.65, 0.035),
    2: (0.83, 0.84, 6.55, 0.051),
    3: (0.94, 0.72, 7.56, 0.455),
    4: (1.00, 0.42, 6.25, 0.015),
    5: (0.73, 0.44, 6.47, 0.163),
    6: (0.96, 0.76, 7.58, 0.206),
    7: (1.00, 0.61, 6.26, 0.013),
    8: (0.87, 0.53, 6.74, 0.043),
}
# The paper's four conclusions as (claim, metric, direction, [(treatment, control), ...])
CONCLUSIONS = [
    (
        "1. physics-informed losses raise success over L1 alone",
        [("success_rate", +1, [(k, 1) for k in range(2, 9)])],
    ),
    (
        "2. the Lyapunov loss L3 raises success (vs No. 2, L1+L2)",
        [("success_rate", +1, [(k, 2) for k in (3, 4, 5, 6, 7, 8)])],
    ),
    ("3. the feasibility loss L4 raises the safe rate", [("safe_rate", +1, [(3, 4), (6, 7)])]),
    (
        "4. the auxiliary set raises safe and success rates and lowers tracking error",
        [
            ("success_rate", +1, [(6, 3), (7, 4), (8, 5)]),
            ("safe_rate", +1, [(6, 3), (7, 4), (8, 5)]),
            ("tracking_error", -1, [(6, 3), (7, 4), (8, 5)]),
        ],
    ),
]


def ci95(x: np.ndarray) -> tuple[float, float]:
    """Mean and half-width of the 95% t confidence interval (NaN-free values only)."""
    x = x[~np.isnan(x)]
    if len(x) == 0:
        return math.nan, math.nan
    if len(x) == 1:
        return float(x[0]), math.nan
    return float(x.mean()), float(
        stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    )


def load_runs(
    uri: str, experiment: str, sweep_id: str | None = None
) -> tuple[pd.DataFrame, str, str | None]:
    """Child runs of the sweep as a frame (one row per run); returns (frame, sweep_id, parent)."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise SystemExit(f"pimpcs.experiments.report: no experiment {experiment!r} in {uri}")
    parents = client.search_runs(
        [exp.experiment_id],
        "tags.role = 'sweep_parent'",
        order_by=["attributes.start_time DESC"],
        max_results=1000,
    )
    if sweep_id is None:
        if not parents:
            raise SystemExit(
                f"pimpcs.experiments.report: no sweep found in experiment {experiment!r}"
            )
        sweep_id = parents[0].data.tags["sweep_id"]
    parent = next((p.info.run_id for p in parents if p.data.tags.get("sweep_id") == sweep_id), None)
    runs = client.search_runs(
        [exp.experiment_id], f"tags.sweep_id = '{sweep_id}'", max_results=5000
    )
    rows = []
    for r in runs:
        if r.data.tags.get("role") == "sweep_parent":
            continue
        row = {
            "run_id": r.info.run_id,
            "status": r.info.status,
            "controller": r.data.tags.get("controller"),
            "seed": r.data.tags.get("seed"),
            "loss_set": r.data.tags.get("loss_set"),
            "aux": r.data.tags.get("aux"),
        }
        row |= {k: v for k, v in r.data.metrics.items()}
        rows.append(row)
    df = pd.DataFrame(rows)
    if not rows:
        raise SystemExit(f"pimpcs.experiments.report: sweep {sweep_id} has no runs")
    return df, sweep_id, parent


SUMMARY = ("all/success_rate", "all/safe_rate", "success_rate", "safe_rate", "tracking_error")


def summary_metrics(df: pd.DataFrame) -> dict[str, float]:
    """What a sweep's parent run carries, so the MLflow runs table says it at a glance: the
    number of FINISHED and other runs, and per controller (``<controller>/<metric>``) and over
    all runs (``mean/<metric>``) the mean of the headline test-split metrics of its FINISHED
    runs."""
    done = df[df.status == "FINISHED"] if "status" in df else df
    out = {"runs_finished": float(len(done)), "runs_not_finished": float(len(df) - len(done))}
    for k in SUMMARY:
        if k not in done or done[k].isna().all():
            continue
        out[f"mean/{k}"] = float(done[k].mean())
        for c, g in done.groupby("controller", dropna=True):
            if g[k].notna().any():
                out[f"{c}/{k}"] = float(g[k].mean())
    return out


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


def summarise(df: pd.DataFrame, prefix: str = "") -> pd.DataFrame:
    ok = df[df.status == "FINISHED"]
    out = []
    for c in sorted(df.controller.dropna().unique(), key=lambda v: (not v.isdigit(), v.zfill(3))):
        sub = ok[ok.controller == c]
        row = {
            "controller": c,
            "losses": LOSSES.get(int(c), "") if c.isdigit() else c,
            "aux": "Yes" if c.isdigit() and int(c) >= 6 else "",
            "n_seeds": len(sub),
            "n_failed": int((df[df.controller == c].status != "FINISHED").sum()),
        }
        for m in METRICS:
            col = prefix + m
            vals = sub[col].to_numpy(float) if col in sub else np.array([])
            row[m], row[m + "_ci95"] = ci95(vals)
            if c.isdigit() and int(c) in PAPER and not prefix:
                row["paper_" + m] = PAPER[int(c)][METRICS.index(m)]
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
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in t.iterrows():
        cells = [
            str(r.controller),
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


def _scenarios(prefix: str, outcomes: dict) -> list[str]:
    """The scenarios whose episodes a metric prefix averages (``all/``: every one)."""
    if prefix == "all/":
        return sorted(outcomes["scenarios"])
    return {"": ["nominal"], "ood_": ["ood"]}.get(prefix, [prefix.rstrip("/")])


def compare(
    ok: pd.DataFrame, a: str, b: str, metric: str, prefix: str = "", outcomes: dict | None = None
) -> Comparison:
    """No. ``a`` minus No. ``b`` on ``prefix + metric`` over the FINISHED runs ``ok``: paired by
    episode (rates, where every seed of both has ``outcomes.json`` on the same episodes), paired
    over seeds (continuous metrics), else the unpaired Welch test, whose ``note`` says why."""
    col = prefix + metric
    ra, rb = ok[ok.controller == a], ok[ok.controller == b]
    names = {"metric": col, "treatment": a, "control": b}

    def unpaired(note: str) -> Comparison:
        return paired.welch(ra[col].to_numpy(float), rb[col].to_numpy(float), **names, note=note)

    if "seed" not in ok:
        return unpaired("no seed tags")
    first = {c: r.drop_duplicates("seed").set_index("seed") for c, r in ((a, ra), (b, rb))}
    seeds = sorted(set(first[a].index) & set(first[b].index), key=str)
    if not seeds:
        return unpaired("no seed in common")
    if metric not in paired.BINARY:
        return paired.paired_seeds(
            first[a].loc[seeds, col].to_numpy(float), first[b].loc[seeds, col].to_numpy(float),
            **names,
        )  # fmt: skip
    outcomes = outcomes or {}
    runs = [(first[a].loc[s].get("run_id"), first[b].loc[s].get("run_id")) for s in seeds]
    if any(outcomes.get(x) is None for r in runs for x in r):
        return unpaired(f"runs without {OUTCOMES}")
    try:
        pairs = [
            paired.pair_outcomes(
                outcomes[x], outcomes[y], _scenarios(prefix, outcomes[x]), paired.BINARY[metric]
            )
            for x, y in runs
        ]
    except EpisodeMismatch as e:
        return unpaired(f"not paired: {e}")
    return paired.paired_binary(pairs, **names)


def claim_comparisons(
    df: pd.DataFrame, prefix: str = "", outcomes: dict | None = None
) -> list[list[Comparison]]:
    """Per claim of CONCLUSIONS, its comparisons on ``prefix + metric`` (``all/``: the suite's
    means); a metric the runs do not have, or a controller missing, is left out."""
    ok = df[df.status == "FINISHED"]
    present = set(ok.controller.dropna())
    out = []
    for _, parts in CONCLUSIONS:
        out.append(
            [
                compare(ok, str(a), str(b), metric, prefix, outcomes)
                for metric, _, pairs in parts
                if prefix + metric in ok.columns
                for a, b in pairs
                if str(a) in present and str(b) in present
            ]
        )
    return out


def _g(x: float, spec: str = ".2g") -> str:
    return "n/a" if x is None or math.isnan(x) else format(x, spec)


def evidence(c: Comparison) -> str:
    """One comparison as a line: effect, CI, test, raw and Holm p, MDE, pairs, seeds."""
    lo, hi = c.ci
    ci = "n/a" if math.isnan(lo) else f"[{lo:+.3g}, {hi:+.3g}]"
    txt = (
        f"{c.metric} No.{c.treatment} - No.{c.control} = {_g(c.effect, '+.3g')} {ci}; {c.test}"
        + (f" ({c.note})" if c.note else "")
        + f": p={_g(c.p)}, Holm p={_g(c.p_holm)}, MDE {_g(c.mde)}, "
        f"{c.n_pairs} paired episodes, {c.n_seeds} seeds"
    )
    if c.test == "McNemar exact":
        txt += f" (n10={c.n10}, n01={c.n01}; seed-level paired t p={_g(c.p_seeds)})"
    return txt


def judge(per_claim: list[list[Comparison]]) -> list[dict]:
    """The verdict of each claim from its comparisons' Holm-corrected p-values: supported
    (contradicted) where more than half are significant in (against) the claimed direction."""
    out = []
    for (claim, parts), comps in zip(CONCLUSIONS, per_claim):
        sig = [c for c in comps if not math.isnan(c.p_holm) and c.p_holm < paired.ALPHA]
        # the claimed direction of each comparison's metric (prefix + metric)
        signed = [c.effect * next(s for m, s, _ in parts if c.metric.endswith(m)) for c in sig]
        n_for, n_against = sum(x > 0 for x in signed), sum(x < 0 for x in signed)
        if not comps:
            verdict = "not tested (controllers missing)"
        elif n_for > len(comps) / 2:
            verdict = "supported"
        elif n_against > len(comps) / 2:
            verdict = "contradicted"
        else:
            verdict = "not supported"
        out.append(
            {
                "claim": claim,
                "verdict": verdict,
                "significant_for": int(n_for),
                "significant_against": int(n_against),
                "comparisons": len(comps),
                "evidence": [evidence(c) for c in comps],
                "tests": comps,
            }
        )
    return out


def verdict_sets(
    df: pd.DataFrame, prefixes: list[str], outcomes: dict | None = None
) -> list[list[dict]]:
    """The verdicts on each metric prefix, Holm's correction over all their comparisons together
    (the family of one report)."""
    sets = [claim_comparisons(df, p, outcomes) for p in prefixes]
    flat = iter(with_holm([c for s in sets for cl in s for c in cl]))
    return [judge([[next(flat) for _ in cl] for cl in s]) for s in sets]


def verdicts(df: pd.DataFrame, prefix: str = "", outcomes: dict | None = None) -> list[dict]:
    """The paper's conclusions tested on ``prefix + metric``, Holm over these comparisons."""
    return verdict_sets(df, [prefix], outcomes)[0]


def verdict_legend(vs: list[dict]) -> list[str]:
    """What the verdict tables' columns mean, and which tests the report fell back on."""
    comps = [c for x in vs for c in x["tests"]]
    n_welch = sum(c.test.startswith("Welch") for c in comps)
    lines = [
        f"Each comparison is treatment - control; a claim's comparison counts where its Holm p "
        f"(Holm's correction over all {len(comps)} comparisons of this report) is below "
        f"{paired.ALPHA}. Rates: exact McNemar test on the discordant episodes (n10: only the "
        f"treatment succeeds, n01: only the control), paired by episode within each seed and "
        f"pooled over seeds; effect = (n10 - n01) / paired episodes, CI by a bootstrap of "
        f"episodes within seeds, MDE = (z(0.975) + z(0.8)) sqrt(discordance rate / paired "
        f"episodes), the smallest effect detected with power {paired.POWER} at alpha "
        f"{paired.ALPHA}. McNemar holds the trained networks fixed; the seed-level p (paired t "
        f"over seeds of the per-seed differences) says whether the difference holds across "
        f"training seeds. Tracking error: paired t test over seeds.",
    ]
    if n_welch:
        lines += [
            "",
            f"**{n_welch} comparisons fell back to the unpaired Welch test over seeds** (reason "
            f"in the test column: runs logged before `{OUTCOMES}`, or runs that met different "
            f"episodes).",
        ]
    return lines


def verdict_table(comps: list[Comparison]) -> list[str]:
    """A claim's comparisons as a markdown table."""
    head = ["comparison", "test", "effect", "95% CI", "p", "Holm p", "MDE", "paired episodes"]
    head += ["seeds", "seed-level p"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in comps:
        lo, hi = c.ci
        cells = [
            f"{c.metric} No.{c.treatment} - No.{c.control}",
            c.test + (f": {c.note}" if c.note else ""),
            _g(c.effect, "+.3f"),
            "n/a" if math.isnan(lo) else f"[{lo:+.3f}, {hi:+.3f}]",
            _g(c.p, ".2g"),
            _g(c.p_holm, ".2g"),
            _g(c.mde, ".3f"),
            str(c.n_pairs) if c.n_pairs else "-",
            str(c.n_seeds),
            _g(c.p_seeds, ".2g") if c.test == "McNemar exact" else "-",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot_rates(t: pd.DataFrame, path: Path, runs: pd.DataFrame | None = None) -> Path:
    """Success and safe rate per controller: mean bars, 95% CI, each seed as a dot, paper's x."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(t))
    fig, ax = plt.subplots(figsize=(8, 3.8))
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
    ax.set_xticks(x, [f"No. {c}" for c in t.controller])
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("rate (mean, 95% CI over seeds)")
    ax.legend(loc="lower right")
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
        if c.endswith("/success_rate") and c.count("/") == 1 and not c.startswith(("all/", "val/"))
    ]


def load_baselines(uri: str, parent: str | None) -> dict[str, dict[str, dict[str, float]]]:
    """``{baseline: {scenario: {metric: value}}}`` from the parent's ``baseline/...`` metrics."""
    import mlflow

    if parent is None:
        return {}
    out: dict[str, dict[str, dict[str, float]]] = {}
    for k, v in mlflow.MlflowClient(uri).get_run(parent).data.metrics.items():
        parts = k.split("/")
        if len(parts) == 4 and parts[0] == "baseline":
            out.setdefault(parts[1], {}).setdefault(parts[2], {})[parts[3]] = v
    return out


def scenario_tables(df: pd.DataFrame, base: dict) -> tuple[str, pd.DataFrame]:
    """One table per scenario (test split): controllers (mean ± CI over seeds), then baselines."""
    ok = df[df.status == "FINISHED"]
    prec = {"success_rate": 2, "safe_rate": 2}
    md, rows = [], []
    for sc in scenario_names(df):
        head = ["controller", "seeds", *SCENARIO_COLUMNS]
        md += [f"### {sc}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        ctrls = sorted(ok.controller.dropna().unique(), key=lambda v: (not v.isdigit(), v.zfill(3)))
        for c in ctrls:
            sub = ok[ok.controller == c]
            cells, row = [f"No. {c}" if c.isdigit() else c, str(len(sub))], {"scenario": sc}
            row |= {"controller": c, "n_seeds": len(sub)}
            for m in SCENARIO_COLUMNS:
                col = f"{sc}/{m}"
                vals = sub[col].to_numpy(float) if col in sub else np.array([])
                mean, h = ci95(vals)
                row[m], row[m + "_ci95"] = mean, h
                cells.append(_fmt(mean, h, prec.get(m, 3)))
            rows.append(row)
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


def build_report(uri: str, experiment: str, sweep_id: str | None, out: Path) -> Report:
    df, sweep_id, parent = load_runs(uri, experiment, sweep_id)
    out.mkdir(parents=True, exist_ok=True)
    t, tood = summarise(df), summarise(df, "ood_")
    outcomes = load_outcomes(uri, list(df.run_id)) if "run_id" in df else {}
    v, v_all = verdict_sets(df, ["", "all/"], outcomes)
    scen_md, scen = scenario_tables(df, load_baselines(uri, parent))
    md = [
        f"# Table I regenerated (sweep {sweep_id}, experiment {experiment})",
        "",
        "Every number is from the **test split** (episodes never used for training, tuning or "
        "early stopping). Mean ± 95% CI (t) over seeds; best per column in bold; the paper's "
        "single-model values (its Table I) beside ours. Nominal scenario:",
        "",
        markdown_table(t, paper=True),
        "",
        "## Out of distribution (starts outside the convex hull of D)",
        "",
        markdown_table(tood, paper=False),
        "",
        "## Scenarios (test split; baselines: the MPC expert, a full-state LQR, no correction)",
        "",
        scen_md,
        "",
        "## The paper's conclusions",
        "",
        *verdict_legend(v + v_all),
        "",
    ]

    def verdict_lines(vs: list[dict]) -> list[str]:
        lines = []
        for x in vs:
            lines.append(
                f"- **{x['claim']}**: {x['verdict']} ({x['significant_for']} of "
                f"{x['comparisons']} comparisons significantly in the claimed direction after "
                f"Holm, {x['significant_against']} against)"
            )
            if x["tests"]:
                lines += ["", *verdict_table(x["tests"]), ""]
        return lines

    md += ["On the nominal scenario (the paper's evaluation):", ""] + verdict_lines(v)
    md += ["", "On the whole suite (`all/`: every scenario's episodes of each run):", ""]
    md += verdict_lines(v_all)
    text = "\n".join(md) + "\n"
    files = [out / "table_I.md", out / "table_I.csv", out / "table_I_ood.csv", out / "runs.csv"]
    files.append(out / "scenarios.csv")
    scen.to_csv(files[-1], index=False)
    files.append(out / "comparisons.csv")  # every comparison of the verdicts, one per row
    rows = []
    for scope, vs in (("nominal", v), ("all", v_all)):
        for x in vs:
            for c in x["tests"]:
                row = {"scope": scope, "claim": x["claim"], **asdict(c)}
                row["ci_low"], row["ci_high"] = row.pop("ci")
                rows.append(row)
    pd.DataFrame(rows).to_csv(files[-1], index=False)
    files[0].write_text(text)
    t.to_csv(files[1], index=False)
    tood.to_csv(files[2], index=False)
    df.to_csv(files[3], index=False)
    files.append(plot_rates(t, out / "rates.png", df))
    return Report(t, tood, v, text, files)


def main(argv: list[str] | None = None) -> int:
    from pimpcs.experiments.tracking import resolve_uri

    ap = argparse.ArgumentParser(
        prog="python -m pimpcs.report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--tracking-uri", default=None, help="default: sqlite:///./mlflow.db")
    ap.add_argument("--experiment", default="ablation")
    ap.add_argument("--sweep-id", default=None)
    ap.add_argument("--out", default="reports/ablation")
    ap.add_argument("--no-log", action="store_true", help="do not log to the parent run")
    a = ap.parse_args(argv)
    uri = resolve_uri(a.tracking_uri)
    rep = build_report(uri, a.experiment, a.sweep_id, Path(a.out))
    if not a.no_log:
        import mlflow

        _, sweep_id, parent = load_runs(uri, a.experiment, a.sweep_id)
        if parent:
            client = mlflow.MlflowClient(uri)
            for f in rep.files:
                client.log_artifact(parent, str(f), "report")
    print(rep.markdown)
    print(f"written: {', '.join(str(f) for f in rep.files)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
