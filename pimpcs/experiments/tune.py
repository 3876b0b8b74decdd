"""Optuna tuning as a Hydra sweeper: ``python -m pimpcs +sweep=tune -m``.

An ask-and-tell driver of our own (see README for why not hydra-optuna-sweeper): each trial
samples the search space of ``sweeps/tune.yaml``, launches one Hydra job per seed through the
configured launcher (joblib, ``n_parallel`` trials at a time), and tells Optuna the mean over
seeds of the objectives (success and safe rate by default: multi-objective). A trial with any
failed seed is told FAIL and the study goes on.

Studies live in their own storage (SQLite ``optuna.db`` by default, separate from MLflow's) and
resume by name. Crash recovery is Optuna's own: the driver records a heartbeat for each trial it
runs, a trial whose heartbeat stops for ``grace_period`` seconds is failed by
``optuna.storages.fail_stale_trials`` and re-run with the same parameters by Optuna's retry
callback (the retry carries ``retry_history`` and the user attr ``retry_of``), so no trial is
lost and finished trials are never redone; the MLflow runs of an interrupted trial are closed
KILLED. MLflow gets one parent run per study, a child run per trial (parameters, per-seed and
mean metrics, ``optuna_trial``), the seeds' own runs nested under the trial, and the Pareto
front as a table and a plot on the parent.

``python -m pimpcs.tune show --study NAME`` prints the Pareto front; ``python -m pimpcs.tune
export --study NAME [--trial N] [--out FILE]`` writes a trial as an experiment config (default
``./tuned/experiment/tuned_<study>.yaml``) that ``python -m pimpcs +experiment=tuned_<study>
hydra.searchpath=[file://$PWD/tuned]`` runs directly.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import copy
import inspect
import json
import logging
import math
import os
import socket
import sqlite3
import sys
import threading
import time
import warnings
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf

if TYPE_CHECKING:
    import optuna

log = logging.getLogger(__name__)
TYPES = ("float", "int", "categorical")
SQLITE_TIMEOUT_S = 60.0  # how long an SQLite connection waits for another process's write lock
OPTUNA_TABLES = {"studies", "trials", "version_info"}


def default_storage(base: str | Path | None = None) -> str:
    return f"sqlite:///{(Path(base or Path.cwd()) / 'optuna.db').resolve()}"


# ---- storage ------------------------------------------------------------------------------
def sqlite_path(url: str) -> Path | None:
    """The database file of an SQLite URL (relative to the cwd, as SQLite opens it), else None.

    None also for in-memory SQLite: there is no file to lock or to look for.
    """
    from sqlalchemy.engine import make_url

    u = make_url(url)
    if u.get_backend_name() != "sqlite" or u.database in (None, "", ":memory:"):
        return None
    return Path(u.database)


@contextlib.contextmanager
def first_use_lock(url: str) -> Iterator[None]:
    """Serialise opening (and so creating) an SQLite study storage across processes.

    Optuna creates its schema (tables, version row, alembic stamp) in several transactions the
    first time an ``RDBStorage`` opens a file; processes doing that at once on a new file fail
    with 'table already exists' or a UNIQUE constraint and can leave the schema half made. An
    exclusive ``flock`` on ``<db>.lock`` lets one process create it and the others find it done.
    The lock is a separate file because closing any descriptor of the database file itself
    would drop SQLite's own POSIX locks in this process. A new file is switched to WAL, so the
    drivers' heartbeats and reads do not block each other (SQLite is for one machine anyway).
    Concurrent ``CREATE TABLE`` of one name can fail on PostgreSQL too (a unique violation in
    its catalog): there a session-level advisory lock on the server does what ``flock`` does.
    No-op for other databases and where ``fcntl`` is missing.
    """
    from sqlalchemy.engine import make_url

    if make_url(url).get_backend_name() == "postgresql":
        with _pg_advisory_lock(url):
            yield
        return
    path = sqlite_path(url)
    try:
        import fcntl
    except ImportError:  # not POSIX
        fcntl = None  # type: ignore[assignment]
    if path is None or fcntl is None:
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not path.exists() or path.stat().st_size == 0:
                with contextlib.closing(sqlite3.connect(path, timeout=SQLITE_TIMEOUT_S)) as con:
                    con.execute("PRAGMA journal_mode=WAL")
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


PG_LOCK_KEY = 0x70696D7063  # "pimpc": the advisory lock id of a study storage's first use


@contextlib.contextmanager
def _pg_advisory_lock(url: str) -> Iterator[None]:
    """Hold PostgreSQL's advisory lock ``PG_LOCK_KEY`` on the storage's database meanwhile."""
    import sqlalchemy as sa
    from sqlalchemy.pool import NullPool

    engine = sa.create_engine(url, poolclass=NullPool)
    try:
        with engine.connect() as con:
            con.execute(sa.text("SELECT pg_advisory_lock(:k)"), {"k": PG_LOCK_KEY})
            try:
                yield
            finally:
                con.execute(sa.text("SELECT pg_advisory_unlock(:k)"), {"k": PG_LOCK_KEY})
    finally:
        engine.dispose()


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence Optuna's experimental/deprecation notices for the heartbeat API we rely on, and
    its note that heartbeats are meant for ``Study.optimize`` (we beat for ask-and-tell)."""
    import optuna

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        warnings.filterwarnings("ignore", message="Heartbeat of storage")
        yield


def _retry_class() -> type:
    """Optuna's retry callback: ``RetryHeartbeatStaleTrialCallback`` from 4.9 (where
    ``RetryFailedTrialCallback`` became its deprecated alias), else ``RetryFailedTrialCallback``."""
    import optuna.storages as st

    return getattr(st, "RetryHeartbeatStaleTrialCallback", None) or st.RetryFailedTrialCallback


def rdb_storage(
    url: str,
    *,
    heartbeat_interval: int | None = None,
    grace_period: int | None = None,
    stale_trial_callback: Any = None,
    create_tables: bool = True,
) -> optuna.storages.RDBStorage:
    """An ``RDBStorage`` with SQLite's busy timeout and, if given, heartbeat and retry.

    The callback keyword is ``heartbeat_stale_trial_callback`` from Optuna 4.9 (where
    ``failed_trial_callback`` was deprecated), else ``failed_trial_callback``. With
    ``create_tables=False`` an existing storage is opened without creating tables (Optuna >= the
    version that has ``skip_table_creation``); callers check for the tables first anyway.
    """
    import optuna

    params = inspect.signature(optuna.storages.RDBStorage.__init__).parameters
    kwargs: dict[str, Any] = {}
    if sqlite_path(url) is not None:
        kwargs["engine_kwargs"] = {"connect_args": {"timeout": SQLITE_TIMEOUT_S}}
    if stale_trial_callback is not None:
        key = (
            "heartbeat_stale_trial_callback"
            if "heartbeat_stale_trial_callback" in params
            else "failed_trial_callback"
        )
        kwargs[key] = stale_trial_callback
    if not create_tables and "skip_table_creation" in params:
        kwargs["skip_table_creation"] = True
    with _quiet():
        return optuna.storages.RDBStorage(
            url, heartbeat_interval=heartbeat_interval, grace_period=grace_period, **kwargs
        )


class RetryInterrupted:
    """Optuna's retry callback, run by ``fail_stale_trials`` on a trial whose heartbeat stopped.

    It enqueues the same parameters as a WAITING trial (system attrs ``failed_trial`` and
    ``retry_history``: ``retried_trial_number`` / ``retry_history`` of the callback class). The
    retry gets only the user attr ``retry_of`` (the failed trial's number), not the failed
    trial's ``mlflow_run_id`` or ``interrupted`` marker, which belong to that trial.
    """

    def __init__(self, max_retry: int | None) -> None:
        with _quiet():
            self.inner = _retry_class()(max_retry=max_retry)
        self.max_retry = max_retry

    def __call__(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        retry = copy.deepcopy(trial)
        retry.user_attrs = {"retry_of": trial.number}
        with _quiet():
            history = _retry_class().retry_history(trial)
            self.inner(study, retry)
        if self.max_retry is not None and len(history) >= self.max_retry:
            log.warning(
                "trial %d was interrupted (no heartbeat): FAIL; retried %d times, not again",
                trial.number,
                len(history),
            )
        else:
            log.warning(
                "trial %d was interrupted (no heartbeat): FAIL, parameters re-enqueued",
                trial.number,
            )


def interrupted_trials(trials: Iterable[optuna.trial.FrozenTrial]) -> set[int]:
    """Numbers of the FAIL trials that died running rather than being told FAIL.

    Such a trial was failed by ``fail_stale_trials``: its retry lists it in ``retry_history``,
    or (retries exhausted, or a retry killed before it started) it still carries the
    ``interrupted`` marker the driver sets when a trial starts and clears just before telling it.
    """
    import optuna

    trials = list(trials)  # all of the study's: the retries (WAITING or later) carry the history
    with _quiet():
        retried = {n for t in trials for n in _retry_class().retry_history(t)}
    return {
        t.number
        for t in trials
        if t.state == optuna.trial.TrialState.FAIL
        and (t.number in retried or t.user_attrs.get("interrupted"))
    }


class _Heartbeat:
    """Optuna heartbeats for the trials this driver runs.

    ``Study.optimize`` runs a heartbeat thread per trial; ask-and-tell has none, so the driver
    beats for its trials itself (``RDBStorage.record_heartbeat``) every ``interval`` seconds
    while their seeds run in other processes. Once the driver dies the beats stop, and the
    trial goes stale after the storage's grace period.
    """

    def __init__(self, storage: optuna.storages.RDBStorage, interval: int) -> None:
        self.storage, self.interval = storage, interval
        self.ids: set[int] = set()
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread: threading.Thread | None = None

    def add(self, trial_id: int) -> None:
        self.storage.record_heartbeat(trial_id)  # at once: the trial is covered from now on
        with self.lock:
            self.ids.add(trial_id)

    def discard(self, trial_id: int) -> None:
        with self.lock:
            self.ids.discard(trial_id)

    def __enter__(self) -> _Heartbeat:
        self.stop.clear()
        self.thread = threading.Thread(target=self._run, name="optuna-heartbeat", daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        if self.thread is not None:
            self.thread.join()

    def _run(self) -> None:
        while not self.stop.wait(self.interval):
            with self.lock:
                ids = sorted(self.ids)
            for i in ids:
                try:
                    self.storage.record_heartbeat(i)
                except Exception as e:  # noqa: BLE001 - a missed beat; the next one may succeed
                    log.warning("heartbeat of Optuna trial id %d failed: %s", i, e)


# ---- search space -------------------------------------------------------------------------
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
    """Ask-and-tell Hydra sweeper: one job per (trial, seed), the mean over seeds told Optuna.

    ``heartbeat_interval`` / ``grace_period`` (seconds) are Optuna's heartbeat settings: a trial
    without a heartbeat for ``grace_period`` is failed and, up to ``max_retry`` times, retried.
    """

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
        heartbeat_interval: int = 10,
        grace_period: int = 30,
        max_retry: int | None = 3,
        ensemble: bool = False,
        refill: bool = True,
    ) -> None:
        super().__init__()
        if n_trials < 1 or n_parallel < 1 or not seeds:
            raise ValueError("hydra.sweeper: n_trials, n_parallel >= 1 and seeds non-empty")
        if not 1 <= int(heartbeat_interval) < int(grace_period):
            raise ValueError(
                "hydra.sweeper: need 1 <= heartbeat_interval < grace_period (seconds), got "
                f"{heartbeat_interval} and {grace_period}"
            )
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
        self.heartbeat_interval, self.grace_period = int(heartbeat_interval), int(grace_period)
        self.max_retry = None if max_retry is None else int(max_retry)
        # one job per trial training its seeds as one stacked ensemble (ensemble_seeds)
        self.ensemble = bool(ensemble)
        # start the next trial when one ends (true), or n_parallel at a time (false)
        self.refill = bool(refill)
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
    def _study(self) -> optuna.Study:
        """Create or load the study on a heartbeat storage whose stale trials are retried."""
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
        if n0 := len(study.get_trials(deepcopy=False)):
            # resumed (or joined): a sampler seeded as at the start would propose the first
            # trials' parameters again; a new study with one driver stays reproducible
            study.sampler = sampler(self.sampler_seed + n0)
        self.study_id = self.rdb.get_study_id_from_name(self.study_name)
        self.beat = _Heartbeat(self.rdb, self.heartbeat_interval)
        return study

    def _trial_id(self, number: int) -> int:
        return self.rdb.get_trial_id_from_study_id_trial_number(self.study_id, number)

    def _ask(self, study: optuna.Study) -> optuna.Trial:
        """Ask a trial (a waiting retry first), start its heartbeat and mark it in flight.

        ``interrupted`` is written True now and False just before the trial is told, so a trial
        whose driver dies in between still says so once Optuna has failed it.
        """
        import optuna

        with _quiet():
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

    def _fail_stale(self, study: optuna.Study, wait: bool) -> None:
        """Fail (and so retry) the trials whose heartbeat stopped.

        With ``wait`` (at resume) the trials still RUNNING get one heartbeat now and are polled
        until they go stale, at most ``grace_period`` + 3 s: a driver killed moments ago left
        fresh heartbeats, and a trial killed before its first one (or left by a version without
        heartbeats) would otherwise never go stale. A trial another live driver runs keeps
        beating and stays RUNNING.
        """
        import optuna

        RUNNING = optuna.trial.TrialState.RUNNING
        with _quiet():
            optuna.storages.fail_stale_trials(study)
        running = {t.number for t in study.get_trials(deepcopy=False, states=(RUNNING,))}
        if not wait or not running:
            return
        log.warning(
            "trials %s are RUNNING: waiting up to %d s for their heartbeats to go stale",
            sorted(running),
            self.grace_period + 3,
        )
        for n in running:
            self.rdb.record_heartbeat(self._trial_id(n))
        deadline = time.monotonic() + self.grace_period + 3
        while running and time.monotonic() < deadline:
            time.sleep(0.5)
            with _quiet():
                optuna.storages.fail_stale_trials(study)
            running &= {t.number for t in study.get_trials(deepcopy=False, states=(RUNNING,))}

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

    def _recover(  # noqa: ANN001
        self, study, client, exp_id: str, parent: str, wait: bool = True
    ) -> None:
        """Undo what a killed process left behind, whichever line it died on.

        Optuna fails the trials whose heartbeat stopped and its retry callback re-enqueues
        their parameters (``_fail_stale``). An interrupted trial killed before its MLflow run
        existed gets one now, so MLflow mirrors Optuna (once: runs are looked up by tag). Then
        every MLflow run of this study still RUNNING is closed with the status its Optuna trial
        has: FINISHED (COMPLETE), FAILED (a told failure) or KILLED (interrupted); runs of a
        trial still RUNNING (another live driver's) are left alone. Runs are found by their
        tags, not by the trial's ``mlflow_run_id`` attribute: a kill can fall between creating
        a run and recording its id in Optuna, or between telling Optuna and closing the run.
        """
        import optuna

        S = optuna.trial.TrialState
        self._fail_stale(study, wait)
        trials = {t.number: t for t in study.get_trials(deepcopy=False)}
        interrupted = interrupted_trials(trials.values())
        study_tag = f"tags.optuna_study = '{self.study_name}'"
        have_run = {
            int(r.data.tags["optuna_trial"])
            for r in _search_all(client, exp_id, f"{study_tag} and tags.role = 'trial'")
        }
        for n in sorted(interrupted - have_run):  # killed before its run existed
            self._trial_run(client, exp_id, parent, trials[n])  # closed KILLED below
        for r in _search_all(client, exp_id, f"{study_tag} and attributes.status = 'RUNNING'"):
            if r.info.run_id == parent or "optuna_trial" not in r.data.tags:
                continue
            n = int(r.data.tags["optuna_trial"])
            t = trials.get(n)
            if t is not None and t.state in (S.RUNNING, S.WAITING):
                continue  # alive in another driver
            if t is not None and t.state == S.COMPLETE:
                status = "FINISHED"
            elif t is not None and t.state == S.FAIL and n not in interrupted:
                status = "FAILED"
            else:
                status = "KILLED"
            client.set_terminated(r.info.run_id, status)

    def _counted(self, study) -> int:  # noqa: ANN001
        """Trials that count towards ``n_trials``: COMPLETE, or told FAIL (not interrupted)."""
        import optuna

        done = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL)
        trials = study.get_trials(deepcopy=False)  # all: a retry names what it retries
        return sum(t.state in done for t in trials) - len(interrupted_trials(trials))

    def _running(self, study) -> int:  # noqa: ANN001
        """Trials RUNNING now (between batches: those of other drivers, or stale ones that
        ``fail_stale_trials`` will fail and re-enqueue once their heartbeat is old enough)."""
        import optuna

        return len(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)))

    # ---- the sweep ------------------------------------------------------------------------
    def sweep(self, arguments: list[str]) -> Any:
        import mlflow

        from pimpcs.experiments.tracking import ensure_experiment, resolve_uri

        assert self.config is not None and self.launcher is not None
        cfg = self.config
        uri = resolve_uri(cfg.tracking.uri)
        exp_id = ensure_experiment(uri, cfg.tracking.experiment)
        client = mlflow.MlflowClient(uri)
        study = self._study()
        with first_use_lock(self.storage):  # drivers starting together make one parent run
            parent = self._mlflow_parent(client, exp_id)
        atexit.register(_terminate_if_running, client, parent, "KILLED")
        self._recover(study, client, exp_id, parent)
        sweep_dir = Path(cfg.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, sweep_dir / "multirun.yaml")
        from pimpcs.experiments.sweep import prewarm

        prewarm(cfg)  # D, P and MPC references once, before parallel jobs
        log.info(
            "study %s in %s: %d of %d trials done; MLflow parent run %s",
            self.study_name,
            self.storage,
            self._counted(study),
            self.n_trials,
            parent,
        )
        job_idx = len(study.trials) * (1 if self.ensemble else len(self.seeds))
        with self.beat:
            if self.refill:
                self._sweep_refilling(study, client, exp_id, parent, arguments, job_idx)
            else:
                self._sweep_batches(study, client, exp_id, parent, arguments, job_idx)
        self._finish(study, client, parent, sweep_dir)
        return None

    def _jobs(self, client, exp_id: str, parent: str, trial, arguments: list[str]) -> tuple:  # noqa: ANN001
        """The MLflow run of an asked trial and the job overrides that run its seeds."""
        run = self._trial_run(client, exp_id, parent, trial)
        trial.set_user_attr("mlflow_run_id", run.info.run_id)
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

    def _told(self, study, client, trial, run_id: str, results: Sequence[Any]) -> None:  # noqa: ANN001
        """Tell a trial the results of its jobs and stop its heartbeat."""
        if self.ensemble:
            per_seed = _values_of_ensemble(results[0], self.seeds, self.objectives)
        else:
            per_seed = [_value(r, self.objectives) for r in results]
        self._tell(study, client, trial, run_id, per_seed)
        self.beat.discard(self._trial_id(trial.number))

    def _sweep_batches(self, study, client, exp_id, parent, arguments, job_idx: int) -> None:  # noqa: ANN001
        """``refill=false``: ``n_parallel`` trials at a time, each batch waiting for its slowest."""
        while (remaining := self.n_trials - self._counted(study)) > 0:
            # trials another live driver runs count as asked: drivers sharing a study
            # stop together at n_trials instead of each adding n_parallel more
            n_ask = min(self.n_parallel, remaining - self._running(study))
            if n_ask <= 0:
                time.sleep(self.heartbeat_interval)
                self._recover(study, client, exp_id, parent, wait=False)
                continue
            trials = [self._ask(study) for _ in range(n_ask)]
            batch, runs, sizes = [], [], []
            for t in trials:
                run_id, jobs = self._jobs(client, exp_id, parent, t, arguments)
                runs.append(run_id)
                sizes.append(len(jobs))
                batch += jobs
            results = self.launcher.launch(batch, initial_job_idx=job_idx)
            job_idx += len(batch)
            i = 0
            for t, run_id, k in zip(trials, runs, sizes):
                self._told(study, client, t, run_id, results[i : i + k])
                i += k
            # like Study.optimize between trials: take over what another driver left stale
            self._recover(study, client, exp_id, parent, wait=False)

    def _sweep_refilling(self, study, client, exp_id, parent, arguments, job_idx: int) -> None:  # noqa: ANN001
        """``refill=true``: a trial starts as soon as one of the ``n_parallel`` ends.

        Each trial's jobs are one launch in a thread of its own (a Hydra launcher returns only
        when all of a batch is done); Optuna, MLflow and the signals stay in this thread. The
        NSGA-II sampler's generations are kept as barriers: the first trial of a generation is
        asked once every trial before it is told, so each generation's parents and the
        sampler's random draws are those of ``refill=false`` and the study asks the same
        parameters. The barrier is every ``population_size`` trials by number, NSGA-II's
        generation while no trial fails (a failed one does not count towards its generation);
        a TPE study (single-objective) proposes from whatever is told by then.
        """
        import queue
        import threading

        done: queue.Queue = queue.Queue()
        inflight: dict[int, tuple[Any, str]] = {}  # trial number -> (trial, its MLflow run)
        generation = getattr(study.sampler, "population_size", None)

        def launch(number: int, jobs: list, idx: int) -> None:
            try:
                done.put((number, self.launcher.launch(jobs, initial_job_idx=idx), None))
            except BaseException as e:  # noqa: BLE001 - handed to the sweeping thread
                done.put((number, None, e))

        try:
            while True:
                remaining = self.n_trials - self._counted(study)
                n_ask = min(self.n_parallel - len(inflight), remaining - self._running(study))
                for _ in range(max(0, n_ask)):
                    n = len(study.get_trials(deepcopy=False))
                    if generation and inflight and n % generation == 0:
                        break  # a generation's first trial: after all before it are told
                    t = self._ask(study)
                    run_id, jobs = self._jobs(client, exp_id, parent, t, arguments)
                    inflight[t.number] = (t, run_id)
                    threading.Thread(
                        target=launch, args=(t.number, jobs, job_idx), daemon=True,
                        name=f"pimpcs-trial-{t.number}",
                    ).start()  # fmt: skip
                    job_idx += len(jobs)
                if not inflight:
                    if remaining <= 0:
                        return
                    time.sleep(self.heartbeat_interval)  # other drivers' trials still run
                    self._recover(study, client, exp_id, parent, wait=False)
                    continue
                while True:
                    try:  # a timeout, so that a signal reaches this thread while it waits
                        number, results, error = done.get(timeout=1.0)
                        break
                    except queue.Empty:
                        continue
                if error is not None:
                    raise error
                t, run_id = inflight.pop(number)
                self._told(study, client, t, run_id, results)
                self._recover(study, client, exp_id, parent, wait=False)
        except BaseException:
            # SIGINT / SIGTERM (SystemExit) or a failed launch: stop the other trials' jobs,
            # as a launcher stops its own batch when interrupted in the calling thread
            from pimpcs.util import signals

            if inflight:
                cancel = getattr(self.launcher, "cancel", None)
                if cancel is not None:
                    cancel()
                signals.stop_workers()
            raise

    def _tell_optuna(self, study, trial, values=None, state=None) -> bool:  # noqa: ANN001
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

    def _tell(self, study, client, trial, run_id: str, per_seed: list) -> None:  # noqa: ANN001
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

    def _finish(self, study, client, parent: str, sweep_dir: Path) -> None:  # noqa: ANN001
        out = sweep_dir / "study"
        out.mkdir(exist_ok=True)
        files = write_front(study, self.objectives, out)
        for f in files:
            client.log_artifact(parent, str(f), "study")
        for k, v in study_summary(study, self.objectives, self.directions).items():
            client.log_metric(parent, k, v)
        client.set_terminated(parent, "FINISHED")
        print((out / "pareto.md").read_text())


def _search_all(client, exp_id: str, filter_string: str) -> list:  # noqa: ANN001
    """Every MLflow run matching the filter, page by page (one page is at most 50 000)."""
    out, token = [], None
    while True:
        page = client.search_runs([exp_id], filter_string, max_results=10_000, page_token=token)
        out += list(page)
        token = page.token
        if not token:
            return out


def _terminate_if_running(client, run_id: str, status: str) -> None:  # noqa: ANN001
    try:
        if client.get_run(run_id).info.status == "RUNNING":
            client.set_terminated(run_id, status)
    except Exception:  # noqa: BLE001 - best effort at interpreter exit
        pass


def _values_of_ensemble(
    r: Any, seeds: Sequence[int], objectives: Sequence[str]
) -> list[dict[str, float] | None]:
    """Per seed, the metrics of an ``ensemble_seeds`` job (``seed<s>/<metric>``), or None."""
    try:
        v = r.return_value
    except Exception:  # noqa: BLE001 - the job raised: every seed failed
        return [None] * len(seeds)
    if not isinstance(v, dict):
        return [None] * len(seeds)
    out = []
    for s in seeds:
        m = {k[len(f"seed{s}/") :]: x for k, x in v.items() if k.startswith(f"seed{s}/")}
        ok = all(isinstance(m.get(k), float) and math.isfinite(m[k]) for k in objectives)
        out.append(m if ok else None)
    return out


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


def study_summary(study, objectives: Sequence[str], directions: Sequence[str]) -> dict:  # noqa: ANN001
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


# ---- command line: show / export ----------------------------------------------------------
class LookupFailed(ValueError):
    """A failed look-up of the tuning CLI: names the option, the value given and what is valid.

    ``main`` prints it as one line and exits 2 (argparse's code for a bad argument).
    """

    def __init__(self, option: str, value: object, why: str) -> None:
        super().__init__(f"{option} {value}: {why}".replace("\n", " "))


def _ranges(numbers: Iterable[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``'0-2, 5'``: trial numbers, short."""
    ns, out, i = sorted(set(numbers)), [], 0
    while i < len(ns):
        j = i
        while j + 1 < len(ns) and ns[j + 1] == ns[j] + 1:
            j += 1
        out.append(str(ns[i]) if i == j else f"{ns[i]}-{ns[j]}")
        i = j + 1
    return ", ".join(out) or "none"


def open_existing_storage(url: str) -> optuna.storages.RDBStorage:
    """Open a storage that must already hold Optuna's tables; never create one.

    For SQLite the file is checked first (exists, is an SQLite database with Optuna's tables,
    read only), since opening a missing file would create it and opening another database
    (MLflow's, say) would add Optuna's tables to it.
    """
    from sqlalchemy.exc import ArgumentError

    try:
        path = sqlite_path(url)
    except ArgumentError:
        raise LookupFailed(
            "--storage", url, "not a database URL (e.g. sqlite:///optuna.db)"
        ) from None
    if path is not None:
        if not path.is_file():
            raise LookupFailed(
                "--storage",
                url,
                f"no such file {path.resolve()} (the default is ./optuna.db in the current "
                "directory: run from where the study was started or pass --storage)",
            )
        try:
            with contextlib.closing(
                sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
            ) as con:
                tables = {
                    r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
                }
        except sqlite3.Error as e:
            raise LookupFailed("--storage", url, f"not an SQLite database ({e})") from None
        if not OPTUNA_TABLES.issubset(tables):
            raise LookupFailed("--storage", url, "not an Optuna storage (no Optuna tables)")
    try:
        return rdb_storage(url, create_tables=False)
    except Exception as e:  # noqa: BLE001 - driver, server or schema-version errors, one line
        raise LookupFailed("--storage", url, f"cannot open: {e}") from None


def load_existing_study(url: str, study_name: str) -> optuna.Study:
    """The study, or a LookupFailed listing the studies that exist."""
    import optuna

    storage = open_existing_storage(url)
    names = optuna.get_all_study_names(storage)
    if study_name not in names:
        where = f"no such study in {url}"
        raise LookupFailed(
            "--study", study_name, f"{where}; studies: {', '.join(sorted(names)) or 'none'}"
        )
    return optuna.load_study(study_name=study_name, storage=storage)


def pick_trial(study: optuna.Study, trial: int | None) -> optuna.trial.FrozenTrial:
    """Trial ``trial`` (COMPLETE), or the best Pareto trial (lexicographic: success, then safe)."""
    import optuna

    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    complete = [n for n, t in trials.items() if t.state == optuna.trial.TrialState.COMPLETE]
    name = study.study_name
    if trial is None:
        front = front_trials(study)
        if not front:
            raise LookupFailed(
                "--study", name, f"has no COMPLETE trial to export ({len(trials)} trials)"
            )
        return max(front, key=lambda t: tuple(t.values))
    if trial not in trials:
        raise LookupFailed(
            "--trial", trial, f"no such trial in study {name}; trials: {_ranges(trials)}"
        )
    t = trials[trial]
    if t.state != optuna.trial.TrialState.COMPLETE:
        raise LookupFailed(
            "--trial",
            trial,
            f"trial {trial} of study {name} is {t.state.name}, not COMPLETE; "
            f"COMPLETE trials: {_ranges(complete)}",
        )
    return t


def export_trial(
    storage: str, study_name: str, trial: int | None, out: Path, base: str | None = None
) -> Path:
    """Write a trial's parameters as a Hydra experiment config (``# @package _global_``).

    Raises LookupFailed (nothing written) for a missing storage, study or trial.
    """
    t = pick_trial(load_existing_study(storage, study_name), trial)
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


def default_export(study_name: str, base: str | Path | None = None) -> Path:
    """``./tuned/experiment/tuned_<study>.yaml``: in the current directory, beside ``optuna.db``
    and ``mlflow.db``, never in the source tree (an installed package's may be read-only, and a
    checkout's would get a file that git sees); the ``experiment/`` level makes ``./tuned`` a
    Hydra search path: ``+experiment=tuned_<study> hydra.searchpath=[file://$PWD/tuned]``."""
    return Path(base or Path.cwd()) / "tuned" / "experiment" / f"tuned_{study_name}.yaml"


def _run_hint(path: Path) -> str:
    """How to run an exported config: the search path its ``experiment/`` folder needs."""
    path = path.resolve()
    conf = Path(__file__).resolve().parents[2] / "conf"
    cmd = f"python -m pimpcs +experiment={path.stem}"
    if path.parent == conf / "experiment":
        return f"run it with: {cmd}"
    if path.parent.name == "experiment":
        return f"run it with: {cmd} 'hydra.searchpath=[file://{path.parent.parent}]'"
    return f"to run it, put it in a folder experiment/ of a Hydra search path and use {cmd}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pimpcs.tune")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="write a trial as an experiment config")
    ex.add_argument("--study", required=True)
    ex.add_argument("--storage", default=None, help="default: sqlite:///./optuna.db")
    ex.add_argument("--trial", type=int, default=None, help="default: best Pareto trial")
    ex.add_argument("--base", default="no6", help="controller config the trial tuned")
    ex.add_argument(
        "--out",
        default=None,
        help="default: ./tuned/experiment/tuned_<study>.yaml (run it with "
        "+experiment=tuned_<study> hydra.searchpath=[file://$PWD/tuned])",
    )
    sh = sub.add_parser("show", help="print the Pareto front of a study")
    sh.add_argument("--study", required=True)
    sh.add_argument("--storage", default=None, help="default: sqlite:///./optuna.db")
    a = ap.parse_args(argv)
    storage = a.storage or default_storage()
    try:
        if a.cmd == "export":
            out = Path(a.out) if a.out else default_export(a.study)
            path = export_trial(storage, a.study, a.trial, out, a.base)
            print(f"wrote {path}; {_run_hint(path)}")
        else:
            study = load_existing_study(storage, a.study)
            front = front_trials(study)
            if not front:
                print(f"study {a.study}: no COMPLETE trial yet ({len(study.trials)} trials)")
            for t in front:
                print(t.number, t.values, json.dumps(t.params))
    except LookupFailed as e:
        print(f"{ap.prog} {a.cmd}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
