"""Crash recovery: what a killed tuning driver leaves behind, undone by the next one.

Optuna's own mechanism: the driver records a heartbeat for each trial it runs (``Heartbeat``), a
trial whose heartbeat stops for ``grace_period`` seconds is failed by
``optuna.storages.fail_stale_trials`` and re-run with the same parameters by Optuna's retry
callback (``RetryInterrupted``: the retry carries ``retry_history`` and the user attr
``retry_of``), so no trial is lost and finished trials are never redone. ``Recovery`` then
closes the MLflow runs of an interrupted trial KILLED, so that MLflow mirrors Optuna.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from pimpcs.plugins.tuning.storage import quiet, retry_class

if TYPE_CHECKING:
    import optuna

log = logging.getLogger(__name__)


class RetryInterrupted:
    """Optuna's retry callback, run by ``fail_stale_trials`` on a trial whose heartbeat stopped.

    It enqueues the same parameters as a WAITING trial (system attrs ``failed_trial`` and
    ``retry_history``: ``retried_trial_number`` / ``retry_history`` of the callback class). The
    retry gets only the user attr ``retry_of`` (the failed trial's number), not the failed
    trial's ``mlflow_run_id`` or ``interrupted`` marker, which belong to that trial.
    """

    def __init__(self, max_retry: int | None) -> None:
        with quiet():
            self.inner = retry_class()(max_retry=max_retry)
        self.max_retry = max_retry

    def __call__(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        retry = copy.deepcopy(trial)
        retry.user_attrs = {"retry_of": trial.number}
        with quiet():
            history = retry_class().retry_history(trial)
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
    # optuna is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    import optuna

    trials = list(trials)  # all of the study's: the retries (WAITING or later) carry the history
    with quiet():
        retried = {n for t in trials for n in retry_class().retry_history(t)}
    return {
        t.number
        for t in trials
        if t.state == optuna.trial.TrialState.FAIL
        and (t.number in retried or t.user_attrs.get("interrupted"))
    }


class Heartbeat:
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

    def __enter__(self) -> Heartbeat:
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
                except Exception as e:  # a missed beat; the next one may succeed
                    log.warning("heartbeat of Optuna trial id %d failed: %s", i, e)


def search_all(client, exp_id: str, filter_string: str) -> list:
    """Every MLflow run matching the filter, page by page (one page is at most 50 000)."""
    out, token = [], None
    while True:
        page = client.search_runs([exp_id], filter_string, max_results=10_000, page_token=token)
        out += list(page)
        token = page.token
        if not token:
            return out


def terminate_if_running(client, run_id: str, status: str) -> None:
    try:
        if client.get_run(run_id).info.status == "RUNNING":
            client.set_terminated(run_id, status)
    except Exception:  # best effort at interpreter exit
        pass


class Recovery:
    """The sweeper's recovery steps (a mixin of :class:`~pimpcs.plugins.tuning.OptunaSweeper`).

    Uses the sweeper's ``study_name``, ``grace_period``, ``rdb`` (the heartbeat storage) and its
    ``_trial_id`` / ``_trial_run`` (:class:`~pimpcs.plugins.tuning.trials.Trials`).
    """

    study_name: str
    grace_period: int
    rdb: Any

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
        with quiet():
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
            with quiet():
                optuna.storages.fail_stale_trials(study)
            running &= {t.number for t in study.get_trials(deepcopy=False, states=(RUNNING,))}

    def _recover(self, study, client, exp_id: str, parent: str, wait: bool = True) -> None:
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
            for r in search_all(client, exp_id, f"{study_tag} and tags.role = 'trial'")
        }
        for n in sorted(interrupted - have_run):  # killed before its run existed
            self._trial_run(client, exp_id, parent, trials[n])  # closed KILLED below
        for r in search_all(client, exp_id, f"{study_tag} and attributes.status = 'RUNNING'"):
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

    def _counted(self, study) -> int:
        """Trials that count towards ``n_trials``: COMPLETE, or told FAIL (not interrupted)."""
        import optuna

        done = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL)
        trials = study.get_trials(deepcopy=False)  # all: a retry names what it retries
        return sum(t.state in done for t in trials) - len(interrupted_trials(trials))

    def _running(self, study) -> int:
        """Trials RUNNING now (between batches: those of other drivers, or stale ones that
        ``fail_stale_trials`` will fail and re-enqueue once their heartbeat is old enough)."""
        import optuna

        return len(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)))
