"""Optuna tuning as a Hydra sweeper: ``python -m pimpcs +sweep=tune -m``.

An ask-and-tell driver of our own (see README for why not hydra-optuna-sweeper): each trial
samples the search space of ``sweeps/tune.yaml``, launches one Hydra job per seed through the
configured launcher (joblib, ``n_parallel`` trials at a time), and tells Optuna the mean over
seeds of the objectives (success and safe rate by default: multi-objective). A trial with any
failed seed is told FAIL and the study goes on.

Studies live in their own storage (SQLite ``optuna.db`` by default, separate from MLflow's) and
resume by name: trials a killed process left RUNNING are marked FAIL (user attr
``interrupted``), their MLflow runs KILLED, and their parameters re-enqueued, so no trial is lost
and finished trials are never redone. MLflow gets one parent run per study, a child run per
trial (parameters, per-seed and mean metrics, ``optuna_trial``), the seeds' own runs nested under
the trial, and the Pareto front as a table and a plot on the parent.

``python -m pimpcs.tune export --study NAME [--trial N]`` writes a trial as an experiment config
that ``python -m pimpcs +experiment=NAME`` runs directly.
"""

from __future__ import annotations

import argparse
import atexit
import json
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)
TYPES = ("float", "int", "categorical")


def default_storage(base: str | Path | None = None) -> str:
    return f"sqlite:///{(Path(base or Path.cwd()) / 'optuna.db').resolve()}"


def distributions(space: dict[str, Any]) -> dict[str, Any]:
    """Optuna distributions keyed by the config key each parameter overrides."""
    import optuna.distributions as od

    out = {}
    for name, p in space.items():
        kind = p.get("type")
        if kind not in TYPES or "key" not in p:
            raise ValueError(
                f"search_space.{name}: needs 'key' and 'type' in {list(TYPES)}, got {dict(p)}"
            )
        if kind == "categorical":
            out[p["key"]] = od.CategoricalDistribution(list(p["choices"]))
            continue
        lo, hi = p["low"], p["high"]
        if not lo <= hi or (p.get("log") and lo <= 0):
            raise ValueError(
                f"search_space.{name}: invalid range [{lo}, {hi}] (log={p.get('log')})"
            )
        if kind == "float":
            out[p["key"]] = od.FloatDistribution(float(lo), float(hi), log=bool(p.get("log")))
        else:
            out[p["key"]] = od.IntDistribution(
                int(lo), int(hi), log=bool(p.get("log")), step=int(p.get("step", 1))
            )
    return out


class OptunaSweeper(Sweeper):
    def __init__(
        self,
        study_name: str,
        n_trials: int,
        search_space: dict[str, Any],
        storage: str | None = None,
        seeds: Sequence[int] = (0, 1, 2),
        n_parallel: int = 2,
        objectives: Sequence[str] = ("val/success_rate", "val/safe_rate"),
        directions: Sequence[str] = ("maximize", "maximize"),
        weighted: dict[str, float] | None = None,
        sampler_seed: int = 0,
    ) -> None:
        super().__init__()
        if n_trials < 1 or n_parallel < 1 or not seeds:
            raise ValueError("hydra.sweeper: n_trials, n_parallel >= 1 and seeds non-empty")
        self.study_name, self.n_trials, self.storage = study_name, int(n_trials), storage
        self.space = (
            OmegaConf.to_container(search_space, resolve=True)
            if isinstance(search_space, DictConfig)
            else dict(search_space)
        )
        self.dists = distributions(self.space)
        self.seeds = [int(s) for s in seeds]
        self.n_parallel = int(n_parallel)
        self.objectives, self.directions = list(objectives), list(directions)
        self.weighted = dict(weighted) if weighted else None
        self.sampler_seed = sampler_seed
        if len(self.objectives) != len(self.directions):
            raise ValueError("hydra.sweeper: objectives and directions differ in length")

    def setup(
        self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig
    ) -> None:
        from hydra.core.plugins import Plugins

        self.hydra_context, self.config = hydra_context, config
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config
        )

    # ---- Optuna / MLflow bookkeeping ------------------------------------------------------
    def _study(self):  # noqa: ANN202
        import optuna

        self.storage = self.storage or default_storage()
        directions = ["maximize"] if self.weighted else self.directions
        sampler = (
            optuna.samplers.TPESampler(seed=self.sampler_seed)
            if len(directions) == 1
            else optuna.samplers.NSGAIISampler(seed=self.sampler_seed, population_size=8)
        )
        return optuna.create_study(
            study_name=self.study_name,
            storage=self.storage,
            directions=directions,
            sampler=sampler,
            load_if_exists=True,
        )

    def _mlflow_parent(self, client, exp_id: str) -> str:  # noqa: ANN001
        runs = client.search_runs(
            [exp_id], f"tags.role = 'study_parent' and tags.optuna_study = '{self.study_name}'"
        )
        if runs:
            client.update_run(runs[0].info.run_id, status="RUNNING")
            return runs[0].info.run_id
        run = client.create_run(
            exp_id,
            run_name=f"study-{self.study_name}",
            tags={
                "role": "study_parent",
                "optuna_study": self.study_name,
                "optuna_storage": self.storage,
            },
        )
        return run.info.run_id

    def _trial_run(self, client, exp_id: str, parent: str, t):  # noqa: ANN001, ANN202
        run = client.create_run(
            exp_id,
            run_name=f"trial-{t.number}",
            tags={
                "mlflow.parentRunId": parent,
                "role": "trial",
                "optuna_trial": str(t.number),
                "optuna_study": self.study_name,
            },
        )
        for k, v in t.params.items():
            client.log_param(run.info.run_id, k, v)
        client.log_param(run.info.run_id, "optuna_trial", t.number)
        return run

    def _recover(self, study, client, exp_id: str, parent: str) -> None:  # noqa: ANN001
        """Undo what a killed process left behind, whichever line it died on.

        Trials left RUNNING become FAIL (user attr ``interrupted``) with their parameters
        re-enqueued. Then every MLflow run of this study still RUNNING is closed with the status
        its Optuna trial has: FINISHED (COMPLETE), FAILED (a told failure) or KILLED
        (interrupted). Runs are found by their tags, not by the trial's ``mlflow_run_id``
        attribute: a kill can fall between creating a run and recording its id in Optuna, or
        between telling Optuna and closing the run.
        """
        import optuna

        S = optuna.trial.TrialState
        for t in study.get_trials(deepcopy=False, states=(S.RUNNING,)):
            study._storage.set_trial_user_attr(t._trial_id, "interrupted", True)
            study._storage.set_trial_state_values(t._trial_id, S.FAIL)
            has_run = client.search_runs(
                [exp_id],
                f"tags.optuna_study = '{self.study_name}' and tags.optuna_trial = '{t.number}'"
                " and tags.role = 'trial'",
            )
            if not has_run:  # killed before its run existed: record it, so MLflow mirrors Optuna
                self._trial_run(client, exp_id, parent, t)  # closed KILLED below
            if t.params:  # killed after sampling: evaluate the same parameters again
                study.enqueue_trial(t.params, user_attrs={"retry_of": t.number})
            log.warning("trial %d was interrupted: marked FAIL, parameters re-enqueued", t.number)
        trials = {t.number: t for t in study.get_trials(deepcopy=False)}
        for r in client.search_runs(
            [exp_id],
            f"tags.optuna_study = '{self.study_name}' and attributes.status = 'RUNNING'",
            max_results=10_000,
        ):
            if r.info.run_id == parent or "optuna_trial" not in r.data.tags:
                continue
            t = trials.get(int(r.data.tags["optuna_trial"]))
            if t is not None and t.state == S.COMPLETE:
                status = "FINISHED"
            elif t is not None and t.state == S.FAIL and not t.user_attrs.get("interrupted"):
                status = "FAILED"
            else:
                status = "KILLED"
            client.set_terminated(r.info.run_id, status)

    def _counted(self, study) -> int:  # noqa: ANN001
        import optuna

        done = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL)
        return sum(
            1
            for t in study.get_trials(deepcopy=False, states=done)
            if not t.user_attrs.get("interrupted")
        )

    # ---- the sweep ------------------------------------------------------------------------
    def sweep(self, arguments: list[str]) -> Any:
        import mlflow

        from pimpcs.tracking import ensure_experiment, resolve_uri

        assert self.config is not None and self.launcher is not None
        cfg = self.config
        uri = resolve_uri(cfg.tracking.uri)
        exp_id = ensure_experiment(uri, cfg.tracking.experiment)
        client = mlflow.MlflowClient(uri)
        study = self._study()
        parent = self._mlflow_parent(client, exp_id)
        atexit.register(_terminate_if_running, client, parent, "KILLED")
        self._recover(study, client, exp_id, parent)
        sweep_dir = Path(cfg.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, sweep_dir / "multirun.yaml")
        from pimpcs.sweep import prewarm

        prewarm(cfg)  # D, P and MPC references once, before parallel jobs
        log.info(
            "study %s in %s: %d of %d trials done; MLflow parent run %s",
            self.study_name,
            self.storage,
            self._counted(study),
            self.n_trials,
            parent,
        )
        job_idx = len(study.trials) * len(self.seeds)
        while (remaining := self.n_trials - self._counted(study)) > 0:
            trials = [study.ask(self.dists) for _ in range(min(self.n_parallel, remaining))]
            batch, runs = [], {}
            for t in trials:
                run = self._trial_run(client, exp_id, parent, t)
                runs[t.number] = run.info.run_id
                t.set_user_attr("mlflow_run_id", run.info.run_id)
                for s in self.seeds:
                    batch.append(
                        [
                            *arguments,
                            *(f"{k}={v}" for k, v in t.params.items()),
                            f"seed={s}",
                            f"tracking.parent_run_id={run.info.run_id}",
                            f"+tracking.tags.optuna_trial={t.number}",
                            f"+tracking.tags.optuna_study={self.study_name}",
                            f"run_name=trial{t.number}-seed{s}",
                        ]
                    )
            results = self.launcher.launch(batch, initial_job_idx=job_idx)
            job_idx += len(batch)
            for i, t in enumerate(trials):
                per_seed = [
                    _value(r, self.objectives)
                    for r in results[i * len(self.seeds) : (i + 1) * len(self.seeds)]
                ]
                self._tell(study, client, t, runs[t.number], per_seed)
        self._finish(study, client, parent, sweep_dir)
        return None

    def _tell(self, study, client, trial, run_id: str, per_seed: list) -> None:  # noqa: ANN001
        import optuna

        failed = [s for s, m in zip(self.seeds, per_seed) if not m]
        for s, m in zip(self.seeds, per_seed):
            for k in self.objectives:
                if m and k in m:
                    client.log_metric(run_id, f"seed{s}_{k}", float(m[k]))
        if failed:
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
            client.set_tag(run_id, "failure_reason", f"seeds {failed} failed or diverged")
            client.set_terminated(run_id, "FAILED")
            log.warning("trial %d FAILED (seeds %s)", trial.number, failed)
            return
        means = {k: float(sum(m[k] for m in per_seed) / len(per_seed)) for k in self.objectives}
        for k, v in means.items():
            client.log_metric(run_id, k, v)
        if self.weighted:
            value = sum(self.weighted.get(k, 0.0) * means[k] for k in self.objectives)
            client.log_metric(run_id, "objective", value)
            study.tell(trial, value)
        else:
            study.tell(trial, [means[k] for k in self.objectives])
        client.set_terminated(run_id, "FINISHED")
        log.info(
            "trial %d: %s (params %s)",
            trial.number,
            {k: round(v, 4) for k, v in means.items()},
            trial.params,
        )

    def _finish(self, study, client, parent: str, sweep_dir: Path) -> None:  # noqa: ANN001
        out = sweep_dir / "study"
        out.mkdir(exist_ok=True)
        files = write_front(study, self.objectives, out)
        for f in files:
            client.log_artifact(parent, str(f), "study")
        client.set_terminated(parent, "FINISHED")
        print((out / "pareto.md").read_text())


def _terminate_if_running(client, run_id: str, status: str) -> None:  # noqa: ANN001
    try:
        if client.get_run(run_id).info.status == "RUNNING":
            client.set_terminated(run_id, status)
    except Exception:  # noqa: BLE001 - best effort at interpreter exit
        pass


def _value(r: Any, objectives: Sequence[str]) -> dict[str, float] | None:
    """A job's metrics, or None if it failed, diverged or returned non-finite objectives."""
    try:
        v = r.return_value
    except Exception:  # noqa: BLE001 - the job raised: a failed seed
        return None
    if not isinstance(v, dict):
        return None
    ok = all(isinstance(v.get(k), float) and math.isfinite(v[k]) for k in objectives)
    return v if ok else None


def front_trials(study) -> list:  # noqa: ANN001
    import optuna

    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    return study.best_trials if done else []


def write_front(study, objectives: Sequence[str], out: Path) -> list[Path]:  # noqa: ANN001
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


def export_trial(
    storage: str, study_name: str, trial: int | None, out: Path, base: str | None = None
) -> Path:
    """Write a trial's parameters as a Hydra experiment config (``# @package _global_``)."""
    import optuna

    study = optuna.load_study(study_name=study_name, storage=storage)
    if trial is None:
        front = front_trials(study)
        if not front:
            raise SystemExit(f"study {study_name} has no complete trial")
        t = max(front, key=lambda t: tuple(t.values))  # lexicographic: success, then safe
    else:
        t = study.trials[trial]
        if t.state != optuna.trial.TrialState.COMPLETE:
            raise SystemExit(f"trial {trial} of {study_name} is {t.state.name}, not COMPLETE")
    nested: dict[str, Any] = {}
    for k, v in t.params.items():
        node = nested
        *parents, leaf = k.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    header = (
        f"# @package _global_\n# Trial {t.number} of Optuna study {study_name} "
        f"({storage}); values {t.values}\n"
    )
    if base:
        header += f"defaults:\n  - override /controller: {base}\n"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(header + OmegaConf.to_yaml(OmegaConf.create(nested)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pimpcs.tune")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="write a trial as conf/experiment/<name>.yaml")
    ex.add_argument("--study", required=True)
    ex.add_argument("--storage", default=None, help="default: sqlite:///./optuna.db")
    ex.add_argument("--trial", type=int, default=None, help="default: best Pareto trial")
    ex.add_argument("--base", default="no6", help="controller config the trial tuned")
    ex.add_argument("--out", default=None, help="default: conf/experiment/tuned_<study>.yaml")
    sh = sub.add_parser("show", help="print the Pareto front of a study")
    sh.add_argument("--study", required=True)
    sh.add_argument("--storage", default=None)
    a = ap.parse_args(argv)
    storage = a.storage or default_storage()
    if a.cmd == "export":
        conf = Path(__file__).resolve().parent.parent / "conf" / "experiment"
        out = Path(a.out) if a.out else conf / f"tuned_{a.study}.yaml"
        path = export_trial(storage, a.study, a.trial, out, a.base)
        print(f"wrote {path}; run it with: python -m pimpcs +experiment={path.stem}")
    else:
        import optuna

        study = optuna.load_study(study_name=a.study, storage=storage)
        for t in front_trials(study):
            print(t.number, t.values, json.dumps(t.params))
    return 0


if __name__ == "__main__":
    sys.exit(main())
