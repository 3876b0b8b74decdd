"""The results page (docs/results.md) regenerated from the stored runs (scripts/results_pages.py).

One script writes the page from the MLflow store, nothing typed by hand. For
each source (an experiment and its sweep, the latest by default) it reads the sweep's runs back
(:func:`pimpcs.analysis.sweep_records.load_runs`), builds the full report into ``--reports``
(Table I, every scenario, the verdicts; :func:`~pimpcs.analysis.report.build_report`) and puts
on the page, per source:

- where the numbers come from: the command that launched the sweep (its parent's parameters),
  its date, the store, the split (test), how many seeds per controller and episodes per
  scenario, and whether each seed met the same episodes;
- **the settings**: every setting of the runs that differs from the current defaults (the
  experiment's config composed with nothing else), so a table measured otherwise says so in
  its heading (``other settings: train.epochs=5 (default 200)``);
- Table I (nominal), the suite split by what the expert solves, a scenario x controller table
  of success / safe rates with the baselines, and each claim's verdict (the comparisons
  themselves: the report's ``table_I.md`` and ``comparisons.csv``).

Every figure is from the test split; nothing is selected on it.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from pimpcs.tracking.store import flatten

# settings the sweep varies on purpose (not "other settings"), and bookkeeping
VARIED = ("controller", "seed", "loss_set.", "aux.", "tracking.", "run_name", "ensemble_",
          "hydra.", "cache_dir", "n_jobs", "backend", "ray_address", "train.threads",
          "eval.timing_runs", "eval.runtime_latency", "eval.plots")  # fmt: skip


@dataclass
class Source:
    experiment: str
    sweep_id: str | None = None
    by: str | None = None  # a run tag the sweep's runs are cells of (data efficiency: cell)

    @classmethod
    def parse(cls, s: str) -> Source:
        """``EXPERIMENT[:SWEEP][@TAG]``: the latest sweep or the one named; ``@TAG``: the
        report per value of the run tag (``@cell``: one Table I per data size)."""
        s, _, by = s.partition("@")
        exp, _, sweep = s.partition(":")
        return cls(exp, sweep or None, by or None)


def _name(c: object) -> str:
    """A comparison's side as the controller's one name (``no8``, ``no1t``)."""
    # hydra, mlflow, omegaconf, scipy and torch are imported where used: a command's config check
    # and --help run without them (docs/development.md, Imports)
    from pimpcs.analysis.table_i import controller_label

    return controller_label(c) if str(c)[:1].isdigit() else str(c)


def _cells(report_md: str, heading: str) -> list[str]:
    """A per-cell report (``@TAG``) on the page: its text without its title, every heading one
    level below the section's."""
    lines = report_md.splitlines()[1:]
    return [("#" * (len(heading) - 1) + ln) if ln.startswith("#") else ln for ln in lines]


def _varying(client, run_ids: list[str], first: dict[str, str]) -> set[str]:
    """The parameters whose value differs between the sweep's runs: the sweep's own factors
    (beyond :data:`VARIED`), never "other settings"."""
    out: set[str] = set()
    for rid in run_ids[1:]:
        p = client.get_run(rid).data.params
        out |= {k for k in set(first) | set(p) if p.get(k) != first.get(k)}
    return out


def _controllers() -> set[str]:
    """The ``controller`` group's options (``conf/controller/*.yaml``)."""
    from pimpcs.config.nodes import CONF

    return {p.stem for p in (CONF / "controller").glob("*.yaml")}


def _varied(key: str) -> bool:
    return any(key == v or key.startswith(v) for v in VARIED)


def default_settings(experiment_overrides: list[str]) -> dict[str, str]:
    """The flattened config of the current defaults with the experiment's own file only (as
    a run logs its parameters)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    from pimpcs.config.nodes import CONF

    GlobalHydra.instance().clear()
    with initialize_config_dir(str(CONF), version_base=None):
        cfg = compose("config", overrides=experiment_overrides)
    GlobalHydra.instance().clear()
    return flatten(OmegaConf.to_container(cfg, resolve=True))


def other_settings(params: dict[str, str], defaults: dict[str, str]) -> list[str]:
    """``key=value (default d)`` for every parameter a run shares with ``defaults`` whose value
    differs (those the sweep varies on purpose left out). Keys on one side only (a setting
    added to the config since the run, or one the run's pipeline filled in) are not values
    the run was measured with differently: :func:`unmatched` counts them."""
    out = []
    for k in sorted(set(params) & set(defaults)):
        if not _varied(k) and params[k] != defaults[k]:
            out.append(f"`{k}={params[k]}` (default {defaults[k]})")
    return out


def unmatched(params: dict[str, str], defaults: dict[str, str]) -> tuple[int, int]:
    """How many keys only the run has, and only the current defaults have."""
    a = {k for k in set(params) - set(defaults) if not _varied(k)}
    b = {k for k in set(defaults) - set(params) if not _varied(k)}
    return len(a), len(b)


def _fmt(m: float, h: float) -> str:
    if m is None or (isinstance(m, float) and math.isnan(m)):
        return "n/a"
    return f"{m:.2f} ± {h:.2f}" if not math.isnan(h) else f"{m:.2f}"


def scenario_matrix(scen: pd.DataFrame, labels: dict[str, str] | None = None) -> list[str]:
    """The report's per-scenario rows as one table: scenarios down, controllers then baselines
    across, ``success / safe`` (mean ± 95% CI for the controllers)."""
    if scen.empty:
        return []
    ctrls = list(dict.fromkeys(scen.controller))
    from pimpcs.analysis.table_i import controller_label

    head = ["scenario", *(controller_label(c) if str(c)[:1].isdigit() else str(c) for c in ctrls)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for sc, g in scen.groupby("scenario", sort=False):
        cells = [f"{sc} ({labels[sc]})" if labels and sc in labels else str(sc)]
        by = {r.controller: r for r in g.itertuples()}
        for c in ctrls:
            r = by.get(c)
            if r is None:
                cells.append("")
                continue
            h1 = getattr(r, "success_rate_ci95", math.nan)
            h2 = getattr(r, "safe_rate_ci95", math.nan)
            h1 = math.nan if h1 is None or pd.isna(h1) else h1
            h2 = math.nan if h2 is None or pd.isna(h2) else h2
            cells.append(f"{_fmt(r.success_rate, h1)} / {_fmt(r.safe_rate, h2)}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def with_random_intervals(scen: pd.DataFrame, ok: pd.DataFrame, outcomes: dict) -> pd.DataFrame:
    """The report's per-scenario rows with each controller's success and safe rate and
    interval recomputed with seeds and episodes random from the runs' outcomes (the report's
    scenario tables: t over the seeds' means); a row whose runs lack outcomes is kept."""
    from pimpcs.analysis import dose

    scen = scen.copy()
    scen["rate_ci"] = ""
    for i, r in scen.iterrows():
        runs = list(ok[ok.controller.astype(str) == str(r.controller)].run_id)
        if not runs:
            continue  # a baseline
        scen.loc[i, "rate_ci"] = dose.OVER_SEEDS
        for m in ("success_rate", "safe_rate"):
            got = dose.rate_interval(runs, m, outcomes, [r.scenario])
            if got is not None:
                scen.loc[i, m], scen.loc[i, m + "_ci95"] = got
                scen.loc[i, "rate_ci"] = dose.RANDOM
    return scen


def design(df: pd.DataFrame, outcomes: dict) -> str:
    """Seeds per controller, episodes per scenario and whether the seeds shared them."""
    ok = df[df.status == "FINISHED"]
    seeds = ok.groupby("controller").seed.nunique()
    per = ", ".join(f"{c}: {n}" for c, n in seeds.items())
    outs = [outcomes.get(r) for r in ok.run_id if outcomes.get(r) is not None]
    if not outs:
        return f"seeds per controller: {per}; no per-episode outcomes"
    n = sorted({v["n"] for o in outs for v in o["scenarios"].values()})
    keys = {(sc, v["key"]) for o in outs for sc, v in o["scenarios"].items()}
    shared = len(keys) == len(outs[0]["scenarios"])
    eps = "/".join(map(str, n))
    how = "the same episodes for every seed" if shared else "each seed its own episodes"
    return (
        f"seeds per controller: {per}; {eps} test episodes per scenario ({how}), "
        f"{len(outs[0]['scenarios'])} scenarios"
    )


def _launch(client, parent: str | None) -> tuple[str, str, str | None]:
    """``(command, date, experiment)``: how the sweep was launched, from its parent run's
    parameters and start time (``unknown`` without a parent)."""
    p = client.get_run(parent) if parent else None
    params = dict(p.data.params) if p else {}
    exp_name = params.pop("experiment", None)
    cmd = " ".join(
        ["python -m pimpcs", *([f"+experiment={exp_name}"] if exp_name else []), "-m"]
        + [f"{k}={v}" for k, v in sorted(params.items())]
    )
    when = (
        dt.datetime.fromtimestamp(p.info.start_time / 1000, dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
        if p
        else "unknown"
    )
    return cmd, when, exp_name


def _settings_line(others: list[str], only_run: int, only_default: int) -> str:
    """The page's **Settings** bullet: the current defaults, or the settings that differ."""
    return (
        "- **Settings**: "
        + (
            "the current defaults of this experiment."
            if not others
            else "measured with settings other than the current defaults: "
            + ", ".join(others)
            + ". These numbers are not the defaults' results."
        )
        + (
            f" (Compared on the settings both have; {only_run} of the run's and "
            f"{only_default} of today's config keys exist on one side only.)"
            if only_run or only_default
            else ""
        )
    )


def _tables(
    heading: str, rep, split: pd.DataFrame, scen: pd.DataFrame, labels: dict, verdicts: Path
) -> list[str]:
    """The source's tables: Table I, the suite split, the scenarios and the verdicts."""
    from pimpcs.analysis.markdown_tables import markdown_table, split_markdown

    return [
        f"{heading}# Table I (nominal scenario, test split)",
        "",
        markdown_table(rep.table, paper=True),
        "",
        f"{heading}# The suite, expert-solved and beyond the expert (test split)",
        "",
        *split_markdown(_split_frame(split)),
        "",
        f"{heading}# Success / safe rate per scenario (test split)",
        "",
        "Mean ± 95% CI with seeds and episodes random (the runs' per-episode outcomes"
        + ("; rows without them: t over seeds" if (scen.rate_ci == "t over seeds").any() else "")
        + "); baselines deterministic, on the same episodes. Each scenario is marked by what "
        "the runs' training saw (`trained_on`: in-distribution, same family or held-out).",
        "",
        *scenario_matrix(scen, labels),
        "",
        f"{heading}# The paper's conclusions (verdicts; test split)",
        "",
        *_verdict_bullets(verdicts, rep),
        "",
    ]


def section(source: Source, uri: str, reports: Path, heading: str = "##") -> tuple[list[str], dict]:
    """One source's part of the page and what it was made from."""
    import mlflow

    from pimpcs.analysis.distribution import scenario_labels
    from pimpcs.analysis.held_out import held_out_section
    from pimpcs.analysis.report import build_report
    from pimpcs.analysis.sweep_records import load_outcomes, load_runs

    df, sweep_id, parent = load_runs(uri, source.experiment, source.sweep_id)
    if not (df.status == "FINISHED").any():
        raise ValueError(
            f"--source {source.experiment}:{sweep_id}: no FINISHED run in that sweep "
            f"({len(df)} runs: {', '.join(sorted(set(df.status)))}); name a finished sweep "
            f"as {source.experiment}:<sweep id>"
        )
    out = reports / f"{source.experiment}-{sweep_id}"
    rep = build_report(
        uri, source.experiment, sweep_id, out, by=source.by, strict_by=bool(source.by)
    )
    client = mlflow.MlflowClient(uri)
    cmd, when, exp_name = _launch(client, parent)
    ok = df[df.status == "FINISHED"]
    first = client.get_run(ok.run_id.iloc[0]).data if len(ok) else None
    child = first.params if first else {}
    # the defaults of that run's controller (a control such as no1t sets training keys)
    ctrl = first.tags.get("controller") if first else None
    picked = [f"controller={ctrl}"] if ctrl and ctrl in _controllers() else []
    defaults = default_settings(([f"+experiment={exp_name}"] if exp_name else []) + picked)
    # what the sweep itself varies between its runs (e.g. the left-out family's data.scenarios)
    varying = _varying(client, list(ok.run_id), dict(child))
    others = other_settings({k: v for k, v in child.items() if k not in varying}, defaults)
    only_run, only_default = unmatched(dict(child), defaults)
    outcomes = load_outcomes(uri, list(ok.run_id))
    scen = with_random_intervals(pd.read_csv(out / "scenarios.csv"), ok, outcomes)
    split = pd.read_csv(out / "suite_split.csv")
    trained = list(ok.trained_on) if "trained_on" in ok else []
    labels = scenario_labels(trained, list(dict.fromkeys(scen.scenario)))
    status = "the current defaults" if not others else "**other settings** (see below)"
    md = [
        f"{heading} `{source.experiment}`: sweep {sweep_id} ({status})",
        "",
        f"- **Command**: `{cmd}` ({when}; store `{uri}`).",
        f"- **Design**: test split; {design(df, outcomes)}; {len(ok)} FINISHED runs"
        + (f", {len(df) - len(ok)} not finished" if len(df) > len(ok) else "")
        + ".",
        _settings_line(others, only_run, only_default),
        f"- **Full report** (every scenario, every comparison): `{out}/table_I.md`, "
        f"`comparisons.csv` (`python -m pimpcs.report --experiment {source.experiment} "
        f"--sweep-id {sweep_id}`).",
        "",
        *(
            _cells(rep.markdown, heading)
            if source.by
            else _tables(heading, rep, split, scen, labels, out / "comparisons.csv")
        ),
        *held_out_section(ok, outcomes, heading + "#"),
    ]
    info = {"sweep_id": sweep_id, "command": cmd, "date": when, "other_settings": others}
    return md, info


def _split_frame(split: pd.DataFrame) -> pd.DataFrame:
    split = split.copy()
    for c in ("expert_solved", "beyond_expert"):
        if c in split:
            split[c] = split[c].fillna("").astype(str)
    split["controller"] = split.controller.astype(str)
    return split


def _verdict_bullets(comp_csv: Path, rep) -> list[str]:
    """Per claim and scope, its verdict: counts of comparisons significant after Holm, and
    those comparisons (every one, significant or not: the report's ``comparisons.csv``)."""
    comp = pd.read_csv(comp_csv) if comp_csv.exists() and comp_csv.stat().st_size > 1 else None
    if comp is None or comp.empty:
        return ["No comparison: the sweep lacks the controllers the claims compare."]
    out = []
    fam = sorted(set(comp.family.dropna())) if "family" in comp else []
    for (scope, claim), g in comp.groupby(["scope", "claim"], sort=False):
        sig = g[g.p_holm < 0.05] if "p_holm" in g else g.iloc[0:0]
        up, down = int((sig.effect > 0).sum()), int((sig.effect < 0).sum())
        eff = "; ".join(
            f"{r.metric} {_name(r.treatment)} - {_name(r.control)} = {r.effect:+.3f} "
            f"[{r.ci_low:+.3f}, {r.ci_high:+.3f}], Holm p {r.p_holm:.2g}"
            for r in sig.itertuples()
        )
        tested = int(g.p_holm.notna().sum()) if "p_holm" in g else 0
        out.append(
            f"- *{scope}*, {claim}: {len(g)} comparisons ({tested} with a test), {up} "
            f"significantly higher and {down} lower after Holm" + (f": {eff}" if eff else "")
        )
    if fam:
        out += ["", "Holm family: " + "; ".join(f"*{f}*" for f in fam) + "."]
    return out


def write_page(sources: list[Source], uri: str, out: Path, reports: Path, argv: list[str]) -> str:
    """The page from ``sources`` into ``out``; returns its text."""
    today = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    cmd = " ".join(["python scripts/results_pages.py", *argv])
    md = [
        "# Results",
        "",
        "<!-- generated by scripts/results_pages.py from the stored runs: do not edit by hand -->",
        "",
        f"Generated by `{cmd}` on {today} from the MLflow store `{uri}`: every table below is "
        "read back from the runs of the sweep it names, with the command, the date, the "
        "number of seeds and episodes and every setting that differs from the current defaults. "
        "All rates are on the **test split** (episodes never used for training, selection or "
        "early stopping); surrogates as mean ± 95% CI with seeds and episodes random "
        "([How the verdicts are drawn](losses.md#how-the-verdicts-are-drawn)), baselines "
        "deterministic. Tables measured with earlier settings (the paper's forms with L2 in "
        "increment units, 5 seeds, Welch tests over seeds) are on "
        "[the dated archive](results_archive.md).",
        "",
    ]
    infos = []
    for s in sources:
        lines, info = section(s, uri, reports)
        md += lines
        infos.append(info)
    text = "\n".join(md).rstrip() + "\n"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return text
