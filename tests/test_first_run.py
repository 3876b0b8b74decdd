"""The main run's MPC references produced in the background."""

from tests.cli import TINY, mlflow_runs, run_cli


def test_references_in_the_background_give_the_same_run(tmp_path):
    """With two workers the MPC's test episodes are produced on a background thread while P is
    fitted and the network trained; the run's metrics equal those of a run that produces them
    in the evaluation (one worker: no background), to the last digit: the same episodes, the
    same solves, each chunk computed alone."""
    base = [a for a in TINY if not a.startswith("n_jobs")]
    # two scenarios: the background's work is the same per scenario, a fifth of the suite's
    base += ["scenario=[planar_quadrotor/nominal,planar_quadrotor/wind]"]
    metrics = {}
    for n in (1, 2):
        d = tmp_path / f"n{n}"
        d.mkdir()
        r = run_cli([*base, f"n_jobs={n}"], d)
        assert r.returncode == 0, r.stderr[-3000:]
        background = "in the background" in r.stdout + r.stderr
        assert background == (n == 2), r.stderr[-3000:]
        (run,) = mlflow_runs(d / "mlflow.db")[1]
        assert run.info.status == "FINISHED"
        metrics[n] = {
            k: v
            for k, v in run.data.metrics.items()
            if not k.startswith(("timing/", "latency", "train/wall"))
        }
    assert metrics[1].keys() == metrics[2].keys()
    assert "mpc/nominal/success_rate" in metrics[1]
    assert metrics[1] == metrics[2]
