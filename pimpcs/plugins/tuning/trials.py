"""One trial: asked of Optuna, run as Hydra jobs (one per seed, or one ensemble job), told the
mean over seeds of the objectives, and mirrored in MLflow.

MLflow gets one parent run per study, a child run per trial (parameters, per-seed and mean
metrics, ``optuna_trial``), the seeds' own runs nested under the trial, and the Pareto front as
a table and a plot on the parent. A trial with any failed seed is told FAIL and the study goes on;
an objective that a finished job did not return at all is a configuration error
(:class:`ObjectiveNotReturned`): the trial is told FAIL and the study stops.
"""

from __future__ import annotations

import difflib
import logging
import math
import os
import socket
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pimpcs.plugins.tuning.recovery import Heartbeat, Recovery, RetryInterrupted
from pimpcs.plugins.tuning.results import study_description, study_summary, write_front
from pimpcs.plugins.tuning.storage import default_storage, first_use_lock, quiet, rdb_storage
from pimpcs.tracking.run_record import AGGREGATE, ROW_KIND

if TYPE_CHECKING:
    import optuna

log = logging.getLogger(__name__)


class ObjectiveNotReturned(SystemExit):
    """An objective of ``hydra.sweeper.objectives`` that the trial's finished jobs did not
    return: every trial would lack it, so the study stops (exit 2) with the message."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message


class Trials(Recovery):
    """Asking, telling and recording trials (a mixin of
    :class:`~pimpcs.plugins.tuning.OptunaSweeper`, whose ``__init__`` sets the settings
    read here)."""

    storage: str | None
    n_trials: int
    dists: dict[str, Any]
    seeds: list[int]
    objectives: list[str]
    directions: list[str]
    weighted: dict[str, float] | None
    sampler_seed: int
    heartbeat_interval: int
    max_retry: int | None
    ensemble: bool

    def _study(self) -> optuna.Study:
        """Create or load the study on a heartbeat storage whose stale trials are retried."""
        # optuna is imported where used: a command's config check and --help run without it;
        # optuna_dashboard comes from the scale extra, which may be missing (docs/development.md,
        # Imports)
        import optuna

        self.storage = self.storage or default_storage()
        directions = ["maximize"] if self.weighted else self.directions

        def sampler(seed: int) -> optuna.samplers.BaseSampler:
            if len(directions) == 1:
                return optuna.samplers.TPESampler(seed=seed)
            return optuna.samplers.NSGAIISampler(seed=seed, population_size=8)

        with first_use_lock(self.storage):
            self.rdb = rdb_storage(
                self.storage,
                heartbeat_interval=self.heartbeat_interval,
                grace_period=self.grace_period,
                stale_trial_callback=RetryInterrupted(self.max_retry),
            )
            study = optuna.create_study(
                study_name=self.study_name,
                storage=self.rdb,
                directions=directions,
                sampler=sampler(self.sampler_seed),
                load_if_exists=True,
            )
        if not self.weighted and study.metric_names is None:  # the dashboard's axis labels
            study.set_metric_names(list(self.objectives))
        if n0 := len(study.get_trials(deepcopy=False)):
            # resumed (or joined): a sampler seeded as at the start would propose the first
            # trials' parameters again; a new study with one driver stays reproducible
            study.sampler = sampler(self.sampler_seed + n0)
        self.study_id = self.rdb.get_study_id_from_name(self.study_name)
        self.beat = Heartbeat(self.rdb, self.heartbeat_interval)
        return study

    def _trial_id(self, number: int) -> int:
        return self.rdb.get_trial_id_from_study_id_trial_number(self.study_id, number)

    def _ask(self, study: optuna.Study) -> optuna.Trial:
        """Ask a trial (a waiting retry first), start its heartbeat and mark it in flight.

        ``interrupted`` is written True now and False just before the trial is told, so a trial
        whose driver dies in between still says so once Optuna has failed it.
        """
        import optuna

        with quiet():
            t = study.ask(self.dists)
        self.beat.add(self._trial_id(t.number))
        t.set_user_attr("interrupted", True)
        t.set_user_attr("driver", f"{socket.gethostname()}:{os.getpid()}")  # who runs it
        if "retry_of" not in t.user_attrs:
            FAIL = optuna.trial.TrialState.FAIL
            same = [
                o.number
                for o in study.get_trials(deepcopy=False)
                if o.number != t.number and o.state != FAIL and o.params == t.params
            ]
            if same:
                log.warning(
                    "trial %d has the parameters of trial %s: drivers started together on one "
                    "study need different hydra.sweeper.sampler_seed",
                    t.number,
                    same,
                )
        return t

    def _mlflow_parent(self, client, exp_id: str) -> str:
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
                ROW_KIND: AGGREGATE,  # its metrics are the study's best (filterable apart)
                "optuna_study": self.study_name,
                "optuna_storage": self.storage,
            },
        )
        return run.info.run_id

    def _trial_run(self, client, exp_id: str, parent: str, t):
        run = client.create_run(
            exp_id,
            run_name=f"trial-{t.number}",
            tags={
                "mlflow.parentRunId": parent,
                "role": "trial",
                ROW_KIND: AGGREGATE,  # its metrics are means over its seeds' runs
                "optuna_trial": str(t.number),
                "optuna_study": self.study_name,
            },
        )
        for k, v in t.params.items():
            client.log_param(run.info.run_id, k, v)
        client.log_param(run.info.run_id, "optuna_trial", t.number)
        return run

    def _jobs(self, client, exp_id: str, parent: str, trial, arguments: list[str]) -> tuple:
        """The MLflow run of an asked trial and the job overrides that run its seeds."""
        run = self._trial_run(client, exp_id, parent, trial)
        trial.set_user_attr("mlflow_run_id", run.info.run_id)
        _link_note(trial, exp_id, run.info.run_id, parent)
        common = [
            *arguments,
            *(f"{k}={v}" for k, v in trial.params.items()),
            f"tracking.parent_run_id={run.info.run_id}",
            f"+tracking.tags.optuna_trial={trial.number}",
            f"+tracking.tags.optuna_study={self.study_name}",
        ]
        if self.ensemble:  # one job trains the trial's seeds together
            seeds = ",".join(str(s) for s in self.seeds)
            jobs = [[*common, f"seed={self.seeds[0]}", f"ensemble_seeds=[{seeds}]",
                     f"run_name=trial{trial.number}"]]  # fmt: skip
        else:
            jobs = [[*common, f"seed={s}", f"run_name=trial{trial.number}-seed{s}"]
                    for s in self.seeds]  # fmt: skip
        return run.info.run_id, jobs

    def _told(self, study, client, trial, run_id: str, results: Sequence[Any]) -> None:
        """Tell a trial the results of its jobs and stop its heartbeat; an objective that a
        finished job did not return: the trial told FAIL, then :class:`ObjectiveNotReturned`."""
        import optuna

        returned = returned_metrics(results, self.seeds, self.ensemble)
        why = objective_error(self.objectives, returned, trial.number)
        if why is not None:
            if self._tell_optuna(study, trial, state=optuna.trial.TrialState.FAIL):
                client.set_tag(run_id, "failure_reason", why[:5000])
                client.set_terminated(run_id, "FAILED")
            self.beat.discard(self._trial_id(trial.number))
            print(f"pimpcs: configuration error: {why}", file=sys.stderr)
            raise ObjectiveNotReturned(why)
        if self.ensemble:
            per_seed = ensemble_values(results[0], self.seeds, self.objectives)
        else:
            per_seed = [job_values(r, self.objectives) for r in results]
        self._tell(study, client, trial, run_id, per_seed)
        self.beat.discard(self._trial_id(trial.number))

    def _tell_optuna(self, study, trial, values=None, state=None) -> bool:
        """Clear the in-flight marker and tell; False if Optuna already failed the trial
        (its heartbeat was taken as stale by another driver, which re-enqueued it)."""
        import optuna

        try:
            trial.set_user_attr("interrupted", False)
        except optuna.exceptions.UpdateFinishedTrialError:
            log.warning("trial %d was failed as stale while it ran: result dropped", trial.number)
            return False
        study.tell(trial, values, state=state, skip_if_finished=True)
        return True

    def _tell(self, study, client, trial, run_id: str, per_seed: list) -> None:
        import optuna

        failed = [s for s, m in zip(self.seeds, per_seed) if not m]
        for s, m in zip(self.seeds, per_seed):
            for k in self.objectives:
                if m and k in m:
                    client.log_metric(run_id, f"seed{s}_{k}", float(m[k]))
        if failed:
            if self._tell_optuna(study, trial, state=optuna.trial.TrialState.FAIL):
                client.set_tag(run_id, "failure_reason", f"seeds {failed} failed or diverged")
                client.set_terminated(run_id, "FAILED")
            else:
                client.set_terminated(run_id, "KILLED")
            log.warning("trial %d FAILED (seeds %s)", trial.number, failed)
            return
        means = {k: float(sum(m[k] for m in per_seed) / len(per_seed)) for k in self.objectives}
        for k, v in means.items():
            client.log_metric(run_id, k, v)
        if self.weighted:
            value = sum(self.weighted.get(k, 0.0) * means[k] for k in self.objectives)
            client.log_metric(run_id, "objective", value)
            told = self._tell_optuna(study, trial, value)
        else:
            told = self._tell_optuna(study, trial, [means[k] for k in self.objectives])
        client.set_terminated(run_id, "FINISHED" if told else "KILLED")
        log.info(
            "trial %d: %s (params %s)",
            trial.number,
            {k: round(v, 4) for k, v in means.items()},
            trial.params,
        )

    def _finish(self, study, client, parent: str, sweep_dir: Path) -> None:
        out = sweep_dir / "study"
        out.mkdir(exist_ok=True)
        files = write_front(study, self.objectives, out)
        for f in files:
            client.log_artifact(parent, str(f), "study")
        for k, v in study_summary(study, self.objectives, self.directions).items():
            client.log_metric(parent, k, v)
        exp_id = client.get_run(parent).info.experiment_id
        note = study_description(
            study, self.objectives, self.directions, getattr(self, "command", ""), exp_id, parent
        )
        client.set_tag(parent, "mlflow.note.content", note)
        client.set_terminated(parent, "FINISHED")
        print((out / "pareto.md").read_text())


def returned_metrics(
    results: Sequence[Any], seeds: Sequence[int], ensemble: bool
) -> list[dict[str, Any] | None]:
    """Per seed, the metrics its job returned (an ensemble job's ``seed<s>/<metric>`` without
    the prefix), or None where the job failed or returned nothing for that seed."""

    def value(r: Any) -> dict | None:
        try:
            v = r.return_value
        except Exception:  # the job raised
            return None
        return v if isinstance(v, dict) and v else None

    if not ensemble:
        return [value(r) for r in results]
    v = value(results[0]) if results else None
    per = [
        {k[len(f"seed{s}/") :]: x for k, x in v.items() if k.startswith(f"seed{s}/")} if v else {}
        for s in seeds
    ]
    return [m or None for m in per]


def objective_error(
    objectives: Sequence[str], returned: Sequence[dict | None], trial: int
) -> str | None:
    """Why ``objectives`` cannot be told, where a finished job (``returned``: per seed its
    metrics, None where it failed) lacks one: the option, its value, what is missing and the
    metrics the jobs did return; None where every finished job has every objective."""
    got = [m for m in returned if m is not None]
    missing = [k for k in objectives if any(k not in m for m in got)]
    if not missing:
        return None
    names = sorted(set().union(*got))
    hint = ""
    if any(k.startswith("verify/") for k in missing) and not any(
        n.startswith("verify/") for n in names
    ):
        hint = (
            " (the verify/* metrics come from the proof stage of a tracked run: add "
            "verify.enabled=true)"
        )
    close = dict.fromkeys(c for k in missing for c in difflib.get_close_matches(k, names, 4, 0.6))
    parts = [f"the closest {', '.join(close)}"] if close else []
    parts += [f"at the top level {', '.join(n for n in names if '/' not in n)}"]
    parts += [
        f"the groups {', '.join(sorted({n.split('/')[0] + '/*' for n in names if '/' in n}))}"
    ]
    return (
        f"hydra.sweeper.objectives=[{','.join(objectives)}] is invalid: the jobs of trial "
        f"{trial} returned no {', '.join(missing)}{hint}; they returned {len(names)} metrics: "
        + "; ".join(parts)
    )


def ensemble_values(
    r: Any, seeds: Sequence[int], objectives: Sequence[str]
) -> list[dict[str, float] | None]:
    """Per seed, the metrics of an ``ensemble_seeds`` job (``seed<s>/<metric>``), or None."""
    try:
        v = r.return_value
    except Exception:  # the job raised: every seed failed
        return [None] * len(seeds)
    if not isinstance(v, dict):
        return [None] * len(seeds)
    out = []
    for s in seeds:
        m = {k[len(f"seed{s}/") :]: x for k, x in v.items() if k.startswith(f"seed{s}/")}
        ok = all(isinstance(m.get(k), float) and math.isfinite(m[k]) for k in objectives)
        out.append(m if ok else None)
    return out


def job_values(r: Any, objectives: Sequence[str]) -> dict[str, float] | None:
    """A job's metrics, or None if it failed, diverged or returned non-finite objectives."""
    try:
        v = r.return_value
    except Exception:  # the job raised: a failed seed
        return None
    if not isinstance(v, dict):
        return None
    ok = all(isinstance(v.get(k), float) and math.isfinite(v[k]) for k in objectives)
    return v if ok else None


# The MLflow UI address under ``python -m pimpcs.ui``'s default host and port (pimpcs.cli.ui)
UI_BASE = "http://127.0.0.1:5000"


def _link_note(trial, exp_id: str, run_id: str, parent: str) -> None:
    """optuna-dashboard's note of a trial (Markdown, rendered on the trial's page): links to the
    trial's MLflow run and the study's parent run. A user attribute is shown as plain text, so
    the link lives in the note; optuna-dashboard is an optional extra (``scale``): without it
    the trial keeps only ``mlflow_run_id``."""
    try:
        from optuna_dashboard import save_note
    except ImportError:
        return
    run = f"{UI_BASE}/#/experiments/{exp_id}/runs/{run_id}"
    study = f"{UI_BASE}/#/experiments/{exp_id}/runs/{parent}"
    save_note(
        trial,
        f"MLflow run of this trial: [{run_id}]({run}) (its seeds' runs are its children); "
        f"the study's parent run: [{parent}]({study}). The links open under "
        f"`python -m pimpcs.ui` on its default address ({UI_BASE}).",
    )
