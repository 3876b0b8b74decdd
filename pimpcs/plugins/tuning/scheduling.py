"""The two ways a study's trials are scheduled: in batches of ``n_parallel``
(``hydra.sweeper.refill=false``) or refilling each slot as soon as its trial ends (the default)."""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

from pimpcs.plugins.tuning.trials import Trials
from pimpcs.util import interrupts


class Scheduling(Trials):
    """The sweeper's scheduling loops (a mixin of :class:`~pimpcs.plugins.tuning.OptunaSweeper`;
    ``launcher`` is the Hydra launcher it set up)."""

    n_parallel: int
    launcher: Any

    def _sweep_batches(self, study, client, exp_id, parent, arguments, job_idx: int) -> None:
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

    def _sweep_refilling(self, study, client, exp_id, parent, arguments, job_idx: int) -> None:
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
        done: queue.Queue = queue.Queue()
        inflight: dict[int, tuple[Any, str]] = {}  # trial number -> (trial, its MLflow run)
        generation = getattr(study.sampler, "population_size", None)

        def launch(number: int, jobs: list, idx: int) -> None:
            try:
                done.put((number, self.launcher.launch(jobs, initial_job_idx=idx), None))
            except BaseException as e:  # handed to the sweeping thread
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
            if inflight:
                cancel = getattr(self.launcher, "cancel", None)
                if cancel is not None:
                    cancel()
                interrupts.stop_workers()
            raise
