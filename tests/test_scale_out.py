"""Many machines on one: a study shared by two drivers on PostgreSQL, jobs on a Ray cluster,
tracking in an MLflow server on PostgreSQL, and the expert's rollouts as Ray tasks.

The servers are real and local (tests/servers.py, fixtures in tests/conftest.py); the "two
machines" are two driver processes that share nothing but the URLs.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import optuna
import pytest

from tests.cli import TINY, TINY_SPACE, TINY_TUNE, run_cli

pytestmark = pytest.mark.slow


def _study_args(pg_url: str, mlflow_uri: str, ray_address: str, name: str) -> list[str]:
    return [
        "+sweep=tune",
        "-m",
        *TINY_TUNE,
        "hydra.sweeper.n_trials=4",
        "hydra.sweeper.n_parallel=1",
        "hydra.sweeper.seeds=[0]",
        *TINY_SPACE,
        f"hydra.sweeper.study_name={name}",
        f"hydra.sweeper.storage={pg_url}",
        "+hydra.sweeper.heartbeat_interval=1",
        "+hydra.sweeper.grace_period=3",
        "hydra/launcher=pimpcs_ray",
        f"hydra.launcher.address={ray_address}",
        f"tracking.uri={mlflow_uri}",
    ]


def _driver(args: list[str], cwd, sweep_dir: str, log) -> subprocess.Popen:
    env = dict(os.environ, PIMPCS_PROGRESS="0", PYTHONWARNINGS="ignore")
    return subprocess.Popen(
        [sys.executable, "-m", "pimpcs", *args, f"hydra.sweep.dir={sweep_dir}"],
        cwd=cwd,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


@pytest.fixture(scope="module")
def shared_study(tmp_path_factory, pg, mlflow_pg, ray_head):
    """Drivers A and B start at the same instant on a new PostgreSQL study; A is killed
    (SIGKILL, its whole process group) while it runs a trial, then started again."""
    d = tmp_path_factory.mktemp("shared_study")
    url = pg.createdb("optuna")
    args = _study_args(url, mlflow_pg.uri, ray_head.address, "shared")
    logs = {k: open(d / f"driver_{k}.log", "w") for k in ("A", "B", "A2")}  # noqa: SIM115
    procs: list[subprocess.Popen] = []
    try:
        yield _run_drivers(d, url, mlflow_pg.uri, args, logs, procs)
    finally:  # a failed check leaves no driver running
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for f in logs.values():
            f.close()


def _run_drivers(d, url, mlflow_uri, args, logs, procs):
    """Start A and B, kill A in the middle of a job, restart it, wait for all (see above)."""
    a = _driver(args, d, "multirun/A", logs["A"])
    # drivers started together need their own sampler seeds (else both propose the same)
    b = _driver([*args, "hydra.sweeper.sampler_seed=1"], d, "multirun/B", logs["B"])
    procs += [a, b]
    S = optuna.trial.TrialState

    def trials() -> list:
        try:
            return optuna.load_study(study_name="shared", storage=url).trials
        except Exception:
            return []

    import mlflow

    client = mlflow.MlflowClient(mlflow_uri)

    def job_running(n: int) -> bool:
        """Trial ``n``'s job has its own MLflow run open and has not logged its evaluation yet:
        the job is under way on Ray, with its artifacts and model still to log (seconds), so a
        kill now lands before it ends (a kill during that last logging could miss)."""
        exp = client.get_experiment_by_name("tune")
        if exp is None:
            return False
        q = f"tags.optuna_trial = '{n}' and tags.optuna_study = 'shared'"
        runs = client.search_runs([exp.experiment_id], q + " and attributes.status = 'RUNNING'")
        return any(
            r.data.tags.get("role") is None and "suite_success_rate" not in r.data.metrics
            for r in runs
        )

    deadline, killed = time.time() + 600, None
    while time.time() < deadline and a.poll() is None:
        t = trials()
        a_runs = [
            x.number
            for x in t
            if x.state == S.RUNNING and x.user_attrs.get("driver", "").endswith(f":{a.pid}")
        ]
        if sum(x.state == S.COMPLETE for x in t) >= 1 and a_runs and job_running(a_runs[0]):
            killed = True  # in the middle of A's job
            break
        time.sleep(0.2)
    assert killed and a.poll() is None, "driver A finished before it could be killed"
    os.killpg(a.pid, signal.SIGKILL)
    a.wait()
    before = trials()
    t0 = time.time()
    a2 = _driver(args, d, "multirun/A", logs["A2"])
    procs.append(a2)
    assert a2.wait(timeout=900) == 0, (d / "driver_A2.log").read_text()[-4000:]
    assert b.wait(timeout=900) == 0, (d / "driver_B.log").read_text()[-4000:]
    for f in logs.values():
        f.flush()
    return d, url, before, trials(), time.time() - t0


def test_no_trial_lost_or_duplicated(shared_study):
    d, _, before, after, _ = shared_study
    S = optuna.trial.TrialState
    complete = [t for t in after if t.state == S.COMPLETE]
    failed = [t for t in after if t.state == S.FAIL]
    assert len(complete) == 4, [(t.number, t.state) for t in after]  # n_trials, not 4 + extras
    # exactly the trial A was running when killed failed, as interrupted, and was retried once
    running_at_kill = {t.number for t in before if t.state == S.RUNNING}
    assert len(failed) == 1 and failed[0].number in running_at_kill
    assert failed[0].user_attrs["driver"] == before[failed[0].number].user_attrs["driver"]
    assert failed[0].user_attrs["interrupted"] is True
    retries = [t for t in after if t.user_attrs.get("retry_of") == failed[0].number]
    assert len(retries) == 1 and retries[0].state == S.COMPLETE
    assert retries[0].params == failed[0].params
    # no parameter set was run twice to completion; nothing left RUNNING or WAITING
    assert len({tuple(sorted(t.params.items())) for t in complete}) == 4
    assert {t.state for t in after} <= {S.COMPLETE, S.FAIL}
    # both drivers ran jobs on the Ray cluster (the restarted A only if B left it some: B may
    # take the retry and the last trials itself)
    for k in ("A", "B"):
        assert "Ray launcher: 1 jobs" in (d / f"driver_{k}.log").read_text(), k
    assert "of 4 trials done" in (d / "driver_A2.log").read_text()


def test_mlflow_server_mirrors_the_study(shared_study, mlflow_pg):
    import mlflow

    _, _, _, after, _ = shared_study
    client = mlflow.MlflowClient(mlflow_pg.uri)
    exp = client.get_experiment_by_name("tune")
    runs = client.search_runs([exp.experiment_id], "tags.optuna_study = 'shared'", max_results=500)
    assert runs and not [r for r in runs if r.info.status == "RUNNING"]
    trial_runs = {}
    for r in runs:
        if r.data.tags.get("role") == "trial":
            n = int(r.data.tags["optuna_trial"])
            assert n not in trial_runs, f"two MLflow runs for trial {n}"
            trial_runs[n] = r
    S = optuna.trial.TrialState
    want = {S.COMPLETE: "FINISHED", S.FAIL: "KILLED"}
    assert {n: r.info.status for n, r in trial_runs.items()} == {
        t.number: want[t.state] for t in after
    }
    # A was killed while the trial's job ran: the job did not go on (Ray killed the task with
    # its owner) and the resumed driver closed the job's run KILLED
    killed = next(t.number for t in after if t.state == S.FAIL)
    seed_runs = [
        r
        for r in runs
        if r.data.tags.get("optuna_trial") == str(killed) and r.data.tags.get("role") is None
    ]
    assert [r.info.status for r in seed_runs] == ["KILLED"]
    parents = [r for r in runs if r.data.tags.get("role") == "study_parent"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    m = parents[0].data.metrics
    assert m["trials_complete"] == 4 and m["trials_fail"] == 1
    best = max(t.values[0] for t in after if t.state == S.COMPLETE)
    assert m["best/val/success_rate"] == pytest.approx(best)


def test_rollouts_on_ray_equal_loky(tmp_path, ray_head):
    """D generated as Ray tasks (joblib's Ray backend) is the same array for array as with
    loky processes; each from its own empty cache."""
    args = ["start_states=random", "start_states.n=4", "sim.steps=60", "n_jobs=2"]
    args += ["expert.backend=interpreted"]  # the backend of the pool under test, not the solver's
    out = {}
    for b in ("loky", "ray"):
        r = run_cli(
            [*args, f"backend={b}", f"ray_address={ray_head.address}",
             f"cache_dir={tmp_path / b / 'cache'}", f"export_dir={tmp_path / b}"],
            tmp_path,
            module="pimpcs.data",
        )  # fmt: skip
        assert r.returncode == 0, r.stderr[-3000:]
        assert ("rollouts on Ray" in r.stdout + r.stderr) == (b == "ray")
        out[b] = np.load(next((tmp_path / b).glob("*.npz")))
    assert set(out["loky"].files) == set(out["ray"].files)
    for k in out["loky"].files:
        np.testing.assert_array_equal(out["loky"][k], out["ray"][k], err_msg=k)


def test_a_driver_without_the_clusters_token_is_told_what_is_missing(tmp_path, ray_head):
    """The test cluster requires its token (a fresh machine's Ray default). A run with
    ``backend=ray`` and no token (no ``RAY_AUTH_TOKEN_PATH``, an empty home: no
    ``~/.ray/auth_token``), and one with a wrong token, both exit non-zero before anything is
    written, naming the setting, Ray's variables and the command that prints the token; a
    sweep on the Ray launcher with a wrong token names ``hydra.launcher.address`` and leaves
    no run RUNNING. The same commands with the token are the other tests of this file."""
    home = tmp_path / "home"
    home.mkdir()
    wrong = tmp_path / "wrong_token"
    wrong.write_text("0" * 64)
    cases = {
        "none": ({"HOME": str(home)}, ("RAY_AUTH_TOKEN_PATH",)),
        "wrong": ({"HOME": str(home), "RAY_AUTH_TOKEN_PATH": str(wrong)}, ()),
    }
    for name, (env, unset) in cases.items():
        d = tmp_path / name
        d.mkdir()
        r = run_cli(
            [*TINY, "backend=ray", f"ray_address={ray_head.address}", "cache_dir=cache"],
            d,
            extra_env=env,
            unset=unset,
            timeout=300,
        )
        assert r.returncode != 0, name
        err = r.stderr
        assert f"ray_address='{ray_head.address}'" in err, err[-3000:]
        for needle in ("RAY_AUTH_TOKEN_PATH", "~/.ray/auth_token", "ray get-auth-token"):
            assert needle in err, (name, needle, err[-3000:])
        assert ("RAY_AUTH_TOKEN_PATH=" + str(wrong) in err) == (name == "wrong")
        assert not (d / "cache").exists() and not (d / "mlflow.db").exists(), name
    assert not (home / ".ray").exists()  # nothing made a token behind the user's back

    d = tmp_path / "launcher"
    d.mkdir()
    r = run_cli(
        ["+experiment=ablation", "-m", "controller=no1", "seed=0", *TINY,
         "hydra/launcher=pimpcs_ray", f"hydra.launcher.address={ray_head.address}"],
        d,
        extra_env={"HOME": str(home), "RAY_AUTH_TOKEN_PATH": str(wrong)},
        timeout=600,
    )  # fmt: skip
    assert r.returncode != 0
    assert f"hydra.launcher.address='{ray_head.address}'" in r.stderr, r.stderr[-3000:]
    assert "RAY_AUTH_TOKEN_PATH" in r.stderr
    from tests.cli import mlflow_runs

    _, runs = mlflow_runs(d / "mlflow.db", "ablation")
    assert runs and all(x.info.status != "RUNNING" for x in runs)


def test_optuna_dashboard_reads_the_study(shared_study):
    """``optuna-dashboard <storage URL>`` lists the shared study and its trials."""
    import json
    import urllib.request

    from tests.servers import free_port

    _, url, _, after, _ = shared_study
    port = free_port()
    p = subprocess.Popen(
        [str(Path(sys.executable).parent / "optuna-dashboard"), url, "--port", str(port),
         "--host", "127.0.0.1", "--server", "wsgiref", "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        studies, deadline = None, time.monotonic() + 300  # awaited: the API answers
        while studies is None:
            try:
                with urllib.request.urlopen(
                    f"http://127.0.0.1:{port}/api/studies", timeout=30
                ) as r:
                    studies = json.load(r)["study_summaries"]
            except OSError:
                assert p.poll() is None, f"optuna-dashboard exited {p.returncode}"
                assert time.monotonic() < deadline, "optuna-dashboard did not answer in 300 s"
                time.sleep(0.5)
        (s,) = [x for x in studies if x["study_name"] == "shared"]
        with urllib.request.urlopen(
            f"http://127.0.0.1:{port}/api/studies/{s['study_id']}?after=0", timeout=60
        ) as r:
            trials = json.load(r)["trials"]
        assert len(trials) == len(after)
    finally:
        p.terminate()
        p.wait(timeout=30)
