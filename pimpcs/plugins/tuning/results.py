"""A study's results: the Pareto front (or best trial) as Markdown, CSV and a plot, and the
summary metrics of the study's MLflow parent run."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def study_summary(study, objectives: Sequence[str], directions: Sequence[str]) -> dict:
    """The study parent run's metrics: trial counts by state and, per objective, the best value
    of a COMPLETE trial (``best/<objective>``; one weighted objective: ``best/objective``)."""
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
    fig, ax = plt.subplots(figsize=(5, 4))
    if len(df) and len(objectives) >= 2 and objectives[0] in df:
        a, b = objectives[0], objectives[1]
        ax.scatter(df[a], df[b], c="0.6", label="trials")
        ax.scatter(front[a], front[b], c="C3", label="Pareto front")
        for _, r in front.iterrows():
            ax.annotate(str(int(r.trial)), (r[a], r[b]), fontsize=8)
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return [csv, md, png]
