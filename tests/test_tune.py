"""Optuna tuning through the real command line: kill, resume, and agreement with MLflow."""

import multiprocessing as mp
import os
import signal
import sqlite3
import subprocess
import sys
import time
from contextlib import closing

import optuna
import pytest

from pimpcs.plugins.tuning.recovery import interrupted_trials
from tests.cli import TINY, TINY_SPACE, TINY_TUNE, mlflow_runs, run_cli

pytestmark = pytest.mark.slow

STUDY = [
    "+sweep=tune",
    "-m",
    *TINY_TUNE,
    "hydra.sweeper.n_trials=3",  # two done before the kill, the third caught running
    "hydra.sweeper.n_parallel=2",
    "hydra.sweeper.seeds=[0,1]",
    *TINY_SPACE,
    "hydra.sweeper.study_name=t",
    # short heartbeats: the resume right after the kill waits for them to go stale (~20 s);
    # a live driver's beat lagged past 10 s under a load average of ~10 on 2 cores (a fresh
    # clone's suite beside studies and a CPU burner: its own live trial then counted as dead),
    # twice what the suite's two workers make
    "+hydra.sweeper.heartbeat_interval=1",
    "+hydra.sweeper.grace_period=20",
]
SPACE = {"w2": {"key": "weights.w2", "type": "float", "low": 1, "high": 10}}


def _trials(d):
    try:
        return optuna.load_study(study_name="t", storage=f"sqlite:///{d / 'optuna.db'}").trials
    except Exception:  # not created yet
        return []


@pytest.fixture(scope="module")
def resumed(tmp_path_factory, tiny_cache):
    d = tmp_path_factory.mktemp("tune")
    env = dict(os.environ, PIMPCS_PROGRESS="0", PYTHONWARNINGS="ignore")
    study = [*STUDY, tiny_cache]  # D, P and the references loaded, not built, where shared
    p = subprocess.Popen(
        [sys.executable, "-m", "pimpcs", *study],
        cwd=d,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 600
    S = optuna.trial.TrialState
    while time.time() < deadline and p.poll() is None:
        t = _trials(d)
        running = [x for x in t if x.state == S.RUNNING and "mlflow_run_id" in x.user_attrs]
        if sum(x.state == S.COMPLETE for x in t) >= 2 and running:
            break
        time.sleep(0.2)
    assert p.poll() is None, "the study finished before it could be killed"
    os.killpg(p.pid, signal.SIGKILL)  # a crash: the driver and its workers die at once
    p.wait()
    before = _trials(d)
    r = run_cli(study, d, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    return d, before, _trials(d), r


def test_resume_loses_and_duplicates_nothing(resumed):
    d, before, after, _ = resumed
    S = optuna.trial.TrialState
    interrupted = [t for t in before if t.state == S.RUNNING]
    assert interrupted, "the kill should have caught a trial running"
    done_before = {t.number: t for t in before if t.state == S.COMPLETE}
    complete = [t for t in after if t.state == S.COMPLETE]
    assert len(complete) == 3  # the study's n_trials, no more, no fewer
    for n, t in done_before.items():  # finished trials are kept, not redone
        assert after[n].state == S.COMPLETE and after[n].values == t.values
    failed = [t for t in after if t.state == S.FAIL]
    assert {t.number for t in failed} == {t.number for t in interrupted}
    # each is known as interrupted, not as a told failure: by its retry, or by the in-flight
    # marker (a kill between clearing the marker and the tell leaves only the retry; the
    # refilling sweeper tells one trial while another runs, so the kill can land there)
    assert interrupted_trials(after) == {t.number for t in failed}
    retried = {t.user_attrs["retry_of"]: t for t in complete if "retry_of" in t.user_attrs}
    for t in interrupted:  # the interrupted parameters were evaluated after all
        if not t.params:
            continue  # killed between ask and suggest: nothing had started
        # killed between two suggestions, the retry fixes those made and samples the rest
        # (Optuna's retry callback enqueues the parameters the trial has)
        assert t.params.items() <= retried[t.number].params.items()


def test_optuna_and_mlflow_agree(resumed):
    d, _, after, _ = resumed
    S = optuna.trial.TrialState
    client, runs = mlflow_runs(d / "mlflow.db", "tune")
    assert not [r for r in runs if r.info.status == "RUNNING"]
    parents = [r for r in runs if r.data.tags.get("role") == "study_parent"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"  # one parent per study
    trial_runs = {
        int(r.data.tags["optuna_trial"]): r for r in runs if r.data.tags.get("role") == "trial"
    }
    assert set(trial_runs) == {t.number for t in after}
    for t in after:
        r = trial_runs[t.number]
        assert r.data.tags["mlflow.parentRunId"] == parents[0].info.run_id
        if t.state == S.COMPLETE:
            assert r.info.status == "FINISHED"
            assert [r.data.metrics["val/success_rate"], r.data.metrics["val/safe_rate"]] == t.values
            for k, v in t.params.items():
                assert r.data.params[k] == str(v)
            for s in (0, 1):
                assert f"seed{s}_val/success_rate" in r.data.metrics
            seeds = [x for x in runs if x.data.tags.get("mlflow.parentRunId") == r.info.run_id]
            assert sorted(x.data.tags["seed"] for x in seeds) == ["0", "1"]
        else:
            assert r.info.status == "KILLED"
    arts = {a.path for a in client.list_artifacts(parents[0].info.run_id, "study")}
    assert {"study/pareto.md", "study/pareto.png", "study/trials.csv"} <= arts


def test_export_best_trial_runs_directly(resumed):
    d, _, after, _ = resumed
    out = d / "extra" / "experiment" / "tuned_t.yaml"
    r = run_cli(
        ["export", "--study", "t", "--storage", f"sqlite:///{d / 'optuna.db'}", "--out", str(out)],
        d,
        module="pimpcs.tune",
    )
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert "# @package _global_" in text and "override /controller: no6" in text
    r = run_cli(
        [
            "+experiment=tuned_t",
            f"hydra.searchpath=[file://{d / 'extra'}]",
            *TINY,
            "tracking.experiment=tuned",
            "--cfg",
            "job",
            "--resolve",
        ],
        d,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    best = max(
        (t for t in after if t.state == optuna.trial.TrialState.COMPLETE),
        key=lambda t: tuple(t.values),
    )
    assert f"hidden: {best.params['model.hidden']}" in r.stdout
    assert "L4~" in r.stdout  # the No. 6 loss set the study tuned


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
@pytest.mark.filterwarnings("ignore:Heartbeat of storage")
@pytest.mark.parametrize(
    "stage",
    ["asked", "beating", "run_created", "params_logged", "seed_started", "told", "told_fail"],
)
def test_recover_closes_what_any_kill_left(tmp_path, stage):
    """Wherever the driver dies (before a trial's run exists, between creating it and storing
    its id in Optuna -- the window CI once hit -- or between telling Optuna and closing the run),
    resuming leaves no run RUNNING, one run per trial, and MLflow's status mirroring Optuna's.

    The kill is simulated by the heartbeat stopping: ``asked`` dies inside ``study.ask`` before
    the first heartbeat, every later stage after the driver's ``_ask`` recorded one. Optuna's
    ``fail_stale_trials`` fails the trial and its retry callback re-enqueues the parameters."""
    import mlflow

    from pimpcs.plugins.tuning import OptunaSweeper
    from pimpcs.plugins.tuning.storage import retry_class as _retry_class
    from pimpcs.tracking.store import ensure_experiment

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    sw = OptunaSweeper(
        study_name="w",
        n_trials=2,
        search_space=SPACE,
        storage=f"sqlite:///{tmp_path / 'optuna.db'}",
        seeds=[0],
        heartbeat_interval=1,
        grace_period=2,
    )
    study = sw._study()
    exp_id = ensure_experiment(uri, "tune")
    client = mlflow.MlflowClient(uri)
    parent = sw._mlflow_parent(client, exp_id)
    t = study.ask(sw.dists) if stage == "asked" else sw._ask(study)
    tags = {"optuna_trial": str(t.number), "optuna_study": "w"}
    if stage not in ("asked", "beating"):
        run = client.create_run(
            exp_id, tags={"mlflow.parentRunId": parent, "role": "trial", **tags}
        )
    if stage in ("params_logged", "seed_started", "told", "told_fail"):
        client.log_param(run.info.run_id, "weights.w2", t.params["weights.w2"])
    if stage in ("seed_started", "told", "told_fail"):
        seed = client.create_run(exp_id, tags={"mlflow.parentRunId": run.info.run_id, **tags})
    if stage == "told":
        client.set_terminated(seed.info.run_id, "FINISHED")
        assert sw._tell_optuna(study, t, [0.5, 1.0])
    if stage == "told_fail":  # a told failure (a seed diverged) is FAILED, not retried
        client.set_terminated(seed.info.run_id, "FAILED")
        assert sw._tell_optuna(study, t, state=optuna.trial.TrialState.FAIL)
    # ... killed here
    sw._recover(study, client, exp_id, parent)
    sw._recover(study, client, exp_id, parent)  # a second resume changes nothing
    runs = [r for r in client.search_runs([exp_id]) if r.info.run_id != parent]
    expect = {"told": "FINISHED", "told_fail": "FAILED"}.get(stage, "KILLED")
    assert [r.info.status for r in runs] == [expect] * len(runs)
    assert len([r for r in runs if r.data.tags.get("role") == "trial"]) == 1
    S = optuna.trial.TrialState
    assert study.trials[0].state == (S.COMPLETE if stage == "told" else S.FAIL)
    interrupted = stage not in ("told", "told_fail")
    assert sw._counted(study) == (0 if interrupted else 1)
    assert len(study.trials) == (2 if interrupted else 1)  # the retry, once
    if interrupted:
        retry = study.trials[1]
        assert retry.state == S.WAITING and retry.user_attrs == {"retry_of": 0}
        assert _retry_class().retried_trial_number(retry) == 0
        assert _retry_class().retry_history(retry) == [0]
        assert study.ask(sw.dists).params == t.params  # re-enqueued: asked next


def _first_use(storage: str, barrier) -> None:
    """One of four tuning drivers that open a new study at the same instant."""
    from pimpcs.plugins.tuning import OptunaSweeper

    sw = OptunaSweeper(study_name="c", n_trials=4, search_space=SPACE, storage=storage, seeds=[0])
    barrier.wait()
    study = sw._study()
    t = sw._ask(study)
    assert sw._tell_optuna(study, t, [0.5, 1.0])


def test_concurrent_first_use_of_a_new_sqlite_storage(tmp_path):
    """Four processes create the schema and the study of a fresh ``optuna.db`` at once (Optuna
    alone fails with 'table already exists' or a UNIQUE constraint); each adds a trial."""
    db = tmp_path / "optuna.db"
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(4)
    procs = [ctx.Process(target=_first_use, args=(f"sqlite:///{db}", barrier)) for _ in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(300)
    codes = [p.exitcode for p in procs]
    # the spawn context's barrier started multiprocessing's resource tracker: the barrier
    # released, the tracker stopped, so the session's end finds no process of the tests alive
    import gc
    from multiprocessing import resource_tracker

    del barrier, procs
    gc.collect()
    resource_tracker._resource_tracker._stop()
    assert codes == [0] * 4
    with closing(sqlite3.connect(db)) as con:
        assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    assert optuna.get_all_study_names(f"sqlite:///{db}") == ["c"]
    study = optuna.load_study(study_name="c", storage=f"sqlite:///{db}")
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 4
    assert sorted(t.number for t in study.trials) == [0, 1, 2, 3]


def test_optuna_dashboard_shows_the_study_in_a_browser(resumed):
    """``python -m pimpcs.ui --optuna-storage``: optuna-dashboard in Chromium lists the study's
    trials (one row per trial in the storage) and draws the Pareto front of its objectives."""
    from tests.browser import Console, chromium, pimpcs_ui, shot
    from tests.servers import free_port

    d, _, after, _ = resumed
    storage = f"sqlite:///{d / 'optuna.db'}"
    study = optuna.load_study(study_name="t", storage=storage)
    args = ["--tracking-uri", f"sqlite:///{d / 'mlflow.db'}", "--port", str(free_port())]
    args += ["--optuna-storage", storage, "--optuna-port", str(free_port())]
    console = Console()
    with pimpcs_ui(args, d) as ui, chromium() as b:
        (line,) = [x for x in ui.lines if x.startswith("optuna-dashboard on")]
        url = line.rsplit(": ", 1)[1]
        page = b.new_page(viewport={"width": 1600, "height": 1000})
        console.attach(page)
        page.goto(f"{url}/studies/{study._study_id}")
        page.get_by_text("Pareto Front").first.wait_for(timeout=120e3)
        page.get_by_text("val/success_rate").first.wait_for(timeout=60e3)  # the axes' names
        shot(page, "optuna-dashboard")
        page.goto(f"{url}/studies/{study._study_id}/trials")
        for t in study.trials:
            page.get_by_text(f"Trial {t.number}", exact=False).first.wait_for(timeout=60e3)
        # the selected trial's note links its MLflow run (a user attribute would be plain text)
        # (a trial the kill caught between ask and its run's start has none)
        runs = {
            t.user_attrs["mlflow_run_id"] for t in study.trials if "mlflow_run_id" in t.user_attrs
        }
        link = page.locator('a[href^="http://127.0.0.1:5000/#/experiments/"]').first
        link.wait_for(timeout=60e3)
        assert link.get_attribute("href").rsplit("/runs/", 1)[1] in runs
    assert len(study.trials) == len(after)
    assert not console.ours(), console.ours()
