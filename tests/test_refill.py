"""The tuning sweeper's scheduling: refilling a free slot at once, the same parameters as in
batches. The jobs are stand-ins (a launcher whose jobs return a known objective); the study,
its heartbeats and the MLflow store are real (SQLite in a temp dir).

Scheduling is asserted from the order of events, never from wall-clock margins: every job
start and end takes the next number of one counter, and the slow trial's job *blocks* until
trials 1-4 have ended (an event the other jobs set), so "a free slot starts the next trial at
once" holds or fails by order, however loaded the machine is."""

from __future__ import annotations

import itertools
import threading
from pathlib import Path

import optuna
import pytest
from hydra.core.utils import JobReturn, JobStatus

from pimpcs.plugins.tuning import OptunaSweeper
from pimpcs.tracking.store import ensure_experiment

N_TRIALS = 10  # NSGA-II generations of 8: trials 8 and 9 are the second generation
BESIDE = (1, 2, 3, 4)  # refilling, these run and end while trial 0 is still running
WAIT_S = 120.0  # how long trial 0 waits for them (reached only if refilling is broken)


class OrderedLauncher:
    """A trial's job returns ``x`` and ``1 - x`` as its seed-0 objectives and records the
    order numbers of its start and end. With ``block``, trial 0's job waits until the trials
    ``BESIDE`` have ended (or ``WAIT_S`` passed: then ``released`` stays False)."""

    def __init__(self, block: bool) -> None:
        self.block = block
        self.spans: dict[int, tuple[int, int]] = {}
        self.lock = threading.Lock()
        self.order = itertools.count()
        self.beside_done = threading.Event()
        self.released: bool | None = None

    def _tick(self) -> int:
        with self.lock:
            return next(self.order)

    def launch(self, jobs, initial_job_idx):
        out = []
        for overrides in jobs:
            kv = dict(o.split("=", 1) for o in overrides)
            n = int(kv["+tracking.tags.optuna_trial"])
            x = float(kv["x"])
            start = self._tick()
            if n == 0 and self.block:
                self.released = self.beside_done.wait(WAIT_S)
            end = self._tick()
            with self.lock:
                self.spans[n] = (start, end)
                if all(b in self.spans for b in BESIDE):
                    self.beside_done.set()
            out.append(
                JobReturn(
                    status=JobStatus.COMPLETED, _return_value={"seed0/a": x, "seed0/b": 1 - x}
                )
            )
        return out


def _sweep(tmp: Path, refill: bool) -> tuple[list[optuna.trial.FrozenTrial], OrderedLauncher]:
    import mlflow

    sw = OptunaSweeper(
        study_name="s",
        n_trials=N_TRIALS,
        search_space={"x": {"key": "x", "type": "float", "low": 0.0, "high": 1.0}},
        storage=f"sqlite:///{tmp / 'optuna.db'}",
        seeds=[0],
        n_parallel=2,
        objectives=["a", "b"],
        directions=["maximize", "maximize"],
        heartbeat_interval=1,
        grace_period=5,
        ensemble=True,
        refill=refill,
    )
    sw.launcher = OrderedLauncher(block=refill)  # in batches, blocking would deadlock
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    exp_id = ensure_experiment(uri, "tune")
    client = mlflow.MlflowClient(uri)
    study = sw._study()
    parent = sw._mlflow_parent(client, exp_id)
    with sw.beat:
        run = sw._sweep_refilling if refill else sw._sweep_batches
        run(study, client, exp_id, parent, ["+sweep=tune"], 0)
    return study.get_trials(deepcopy=False), sw.launcher


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    out = {}
    for refill in (False, True):
        d = tmp_path_factory.mktemp(f"refill_{refill}")
        out[refill] = (*_sweep(d, refill), d)
    return out


def test_refill_asks_the_parameters_of_batches(both) -> None:
    """NSGA-II's generations are barriers, so both ask the same 10 parameter sets in order
    (the second generation's are bred from the first's told values)."""
    batch, refill = both[False][0], both[True][0]
    assert [t.state for t in refill] == [optuna.trial.TrialState.COMPLETE] * N_TRIALS
    assert [t.params for t in refill] == [t.params for t in batch]
    assert [t.values for t in refill] == [[t.params["x"], 1 - t.params["x"]] for t in refill]


def test_a_free_slot_starts_the_next_trial_at_once(both) -> None:
    """In batches, trial 2 starts only after trial 0 (its batch's other job) has ended;
    refilling, trials 1-4 start and end while trial 0 is still running (trial 0 was released
    by their ends, not by the time-out); trial 8 (the second generation) starts only once
    trials 0-7 have ended."""
    batch, refill = both[False][1], both[True][1]
    assert batch.spans[2][0] > batch.spans[0][1]  # the batch (0, 1) ends with both its trials
    assert refill.released is True, "trial 0 ran alone: trials 1-4 never ended beside it"
    start0, end0 = refill.spans[0]
    assert all(start0 < refill.spans[n][0] < refill.spans[n][1] < end0 for n in BESIDE)
    for spans in (batch.spans, refill.spans):
        assert spans[8][0] > max(spans[n][1] for n in range(8))
        assert spans[9][0] > max(spans[n][1] for n in range(8))


def test_refill_leaves_mlflow_as_optuna_says(both) -> None:
    """Every trial has one MLflow run, FINISHED, with the trial's objective."""
    import mlflow

    d = both[True][2]
    client = mlflow.MlflowClient(f"sqlite:///{d / 'mlflow.db'}")
    exp = client.get_experiment_by_name("tune")
    runs = client.search_runs([exp.experiment_id], "tags.role = 'trial'")
    trials = {t.number: t for t in both[True][0]}
    assert sorted(int(r.data.tags["optuna_trial"]) for r in runs) == list(range(N_TRIALS))
    for r in runs:
        t = trials[int(r.data.tags["optuna_trial"])]
        assert r.info.status == "FINISHED"
        assert r.data.metrics["a"] == pytest.approx(t.params["x"])
