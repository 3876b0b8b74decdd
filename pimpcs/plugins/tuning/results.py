"""A study's results: the Pareto front (or best trial) as Markdown, CSV and a plot, and the
summary metrics of the study's MLflow parent run."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def study_summary(study, objectives: Sequence[str], directions: Sequence[str]) -> dict:
    """The study parent run's metrics: trial counts by state and, per objective, the best value
    of a COMPLETE trial (``best/<objective>``; one weighted objective: ``best/objective``)."""
    # matplotlib, optuna and pandas are imported where used: a command's config check and --help run
    # without them (docs/development.md, Imports)
    import optuna

    S = optuna.trial.TrialState
    trials = study.get_trials(deepcopy=False)
    out = {f"trials_{s.name.lower()}": float(sum(t.state == s for t in trials)) for s in S}
    done = [t for t in trials if t.state == S.COMPLETE and t.values]
    if not done:
        return out
    if len(done[0].values) == 1 and len(objectives) != 1:
        out["best/objective"] = float(max(t.values[0] for t in done))
        return out
    for i, (k, d) in enumerate(zip(objectives, directions)):
        vals = [t.values[i] for t in done]
        out[f"best/{k}"] = float(max(vals) if d == "maximize" else min(vals))
    return out


def front_trials(study) -> list:
    import optuna

    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    return study.best_trials if done else []


def write_front(study, objectives: Sequence[str], out: Path) -> list[Path]:
    """The Pareto front (or best trial) as Markdown and CSV, and a plot of all trials."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    import pandas as pd

    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    best = {t.number for t in front_trials(study)}
    rows = [
        {
            "trial": t.number,
            "pareto": t.number in best,
            **(
                {k: v for k, v in zip(objectives, t.values)}
                if len(t.values) == len(objectives)
                else {"objective": t.values[0]}
            ),
            **t.params,
        }
        for t in done
    ]
    df = pd.DataFrame(rows)
    csv, md, png = out / "trials.csv", out / "pareto.md", out / "pareto.png"
    df.to_csv(csv, index=False)
    front = df[df.pareto] if len(df) else df
    lines = [
        f"# Study {study.study_name}: {len(done)} complete trials, "
        f"{len(front)} on the Pareto front",
        "",
    ]
    if len(front):
        cols = list(front.columns)
        lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for _, r in front.iterrows():
            lines.append(
                "| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in r) + " |"
            )
    md.write_text("\n".join(lines) + "\n")
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    if len(df) and len(objectives) >= 2 and objectives[0] in df:
        a, b = objectives[0], objectives[1]
        ax.scatter(df[a], df[b], c="0.6", label="trials", zorder=2)
        ax.scatter(front[a], front[b], c="C3", label="Pareto front", zorder=3)
        for _, r in front.iterrows():  # beside the marker, never on it
            ax.annotate(f"trial {int(r.trial)}", (r[a], r[b]), xytext=(6, 6),
                        textcoords="offset points", fontsize=8)  # fmt: skip
        ax.set_xlabel(axis_label(a))
        ax.set_ylabel(axis_label(b))
        ax.margins(0.15)
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
    elif len(df) and "objective" in df:  # one (weighted) objective: its value per trial
        ax.plot(df.trial, df.objective, "o", c="0.6", label="trials")
        ax.plot(front.trial, front.objective, "o", c="C3", label="best")
        ax.set_xlabel("trial")
        ax.set_ylabel("objective (weighted sum of the objectives)")
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
    ax.set_title(
        f"Study {study.study_name}: {len(done)} complete trials, means over seeds "
        "(validation split)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return [csv, md, png]


def axis_label(metric: str) -> str:
    """An objective's axis title: its name, split and unit (``val/success_rate``: the fraction
    of the validation episodes that succeeded)."""
    split, _, name = metric.rpartition("/")
    where = {"val": "validation", "": "test"}.get(split.split("/")[0], split)
    unit = {
        "success_rate": "fraction of episodes",
        "safe_rate": "fraction of episodes",
        "landing_time": "s",
        "tracking_error": "m",
    }.get(name, "")
    return f"{metric} ({where} split{', ' + unit if unit else ''})"


def study_description(
    study,
    objectives: Sequence[str],
    directions: Sequence[str],
    command: str,
    experiment_id: str | None = None,
    run_id: str | None = None,
    limit: int = 7900,
) -> str:
    """The study parent's description (markdown, within MLflow's 8,000-character tag limit):
    its objectives and directions, the best trial per objective, the Pareto front (trial,
    values, parameters), the artifacts and the command that runs (or resumes) it."""
    import optuna

    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    n = {s.name.lower(): sum(t.state == s for t in study.trials) for s in optuna.trial.TrialState}
    one = bool(done) and len(done[0].values) == 1 and len(objectives) != 1
    objs = ["objective"] if one else list(objectives)
    dirs = ["maximize"] if one else list(directions)

    def link(path: str) -> str:
        if experiment_id is None or run_id is None:
            return f"`{path}`"
        return f"[`{path}`](#/experiments/{experiment_id}/runs/{run_id}/artifacts/{path})"

    lines = [
        f"**Study {study.study_name}**: {n.get('complete', 0)} complete trials "
        f"({n.get('fail', 0)} failed, {n.get('running', 0)} running); each trial is a run "
        "(`role = trial`, `row_kind = aggregate`: the means over its seeds' runs, nested "
        "under it).",
        "",
        "Objectives (means over the seeds, validation split): "
        + ", ".join(f"`{o}` ({d})" for o, d in zip(objs, dirs)),
        "",
    ]
    if done:
        lines += ["## Best trials", "", "| objective | best | trial |", "|---|---|---|"]
        for i, (o, d) in enumerate(zip(objs, dirs)):
            pick = max if d == "maximize" else min
            t = pick(done, key=lambda t: t.values[i])
            lines.append(f"| `{o}` | {t.values[i]:.4g} | {t.number} |")
        front = front_trials(study)
        keys = sorted({k for t in front for k in t.params})
        head = ["trial", *objs, *keys]
        middle = ["", f"## Pareto front ({len(front)} trials)", ""]
        middle += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for t in sorted(front, key=lambda t: t.number):
            vals = [f"{v:.4g}" for v in t.values]
            ps = [f"{t.params[k]:.4g}" if isinstance(t.params.get(k), float)
                  else str(t.params.get(k, "")) for k in keys]  # fmt: skip
            middle.append("| " + " | ".join([str(t.number), *vals, *ps]) + " |")
    else:
        middle = ["No trial completed yet."]
    end = [
        "",
        f"All trials, the front and its plot: {link('study/trials.csv')}, "
        f"{link('study/pareto.md')}, {link('study/pareto.png')}.",
        "",
        "Run (or resume) the study (from the launch directory):",
        "",
        f"```\n{command}\n```",
        "",
    ]
    text, rest, mid = "\n".join(lines), "\n".join(end), "\n".join(middle)
    if len(text) + len(mid) + len(rest) + 2 > limit:  # the front cut at a row, never the rest
        note = (
            f"\n\n*(front cut to fit MLflow's limit: the whole of it is {link('study/pareto.md')})*"
        )
        mid = mid[: max(0, limit - len(text) - len(rest) - len(note) - 2)]
        mid = mid[: mid.rfind("\n")] + note
    text = f"{text}\n{mid}\n{rest}"
    return text
