"""The tuning sweeper's scheduling: refilling a free slot at once, the same parameters as in
batches. The jobs are timed stand-ins (a launcher whose jobs sleep and return a known
objective); the study, its heartbeats and the MLflow store are real (SQLite in a temp dir)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import optuna
import pytest
from hydra.core.utils import JobReturn, JobStatus

from pimpcs.experiments.tracking import ensure_experiment
from pimpcs.experiments.tune import OptunaSweeper

N_TRIALS = 10  # NSGA-II generations of 8: trials 8 and 9 are the second generation
SLOW = {0: 1.5, 5: 1.0}  # seconds a trial's job takes (others 0.15 s)


class TimedLauncher:
    """A trial's job sleeps ``SLOW.get(trial, 0.15)`` s and returns ``x`` and ``1 - x`` as its
    seed-0 objectives; records when each trial's job ran."""

    def __init__(self) -> None:
        self.spans: dict[int, tuple[float, float]] = {}
        self.lock = threading.Lock()

    def launch(self, jobs, initial_job_idx):  # noqa: ANN001, ANN201
        out = []
        for overrides in jobs:
            kv = dict(o.split("=", 1) for o in overrides)
            n = int(kv["+tracking.tags.optuna_trial"])
            x = float(kv["x"])
            t0 = time.monotonic()
            time.sleep(SLOW.get(n, 0.15))
            with self.lock:
                self.spans[n] = (t0, time.monotonic())
            out.append(
                JobReturn(
                    status=JobStatus.COMPLETED, _return_value={"seed0/a": x, "seed0/b": 1 - x}
                )
            )
        return out


def _sweep(tmp: Path, refill: bool) -> tuple[list[optuna.trial.FrozenTrial], TimedLauncher]:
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
    sw.launcher = TimedLauncher()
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
    """In batches, trial 2 waits for the slow trial 0; refilling, trials 1-4 run beside it;
    trial 8 (the second generation) starts only once trials 0-7 have ended."""
    spans_b = both[False][1].spans
    spans_r = both[True][1].spans
    assert spans_b[2][0] >= spans_b[0][1]  # the batch (0, 1) ends with its slower trial
    slow_end = spans_r[0][1]
    assert all(spans_r[n][1] < slow_end for n in (1, 2, 3, 4))
    assert spans_r[8][0] >= max(spans_r[n][1] for n in range(8))
    wall = {k: max(e for _, e in v[1].spans.values()) - min(s for s, _ in v[1].spans.values())
            for k, v in both.items()}  # fmt: skip
    assert wall[True] < wall[False]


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
