"""Concurrent first use of a new SQLite MLflow store: 4 processes at one instant."""

import multiprocessing as mp

import pytest

N = 4


def _worker(uri: str, barrier, i: int, q) -> None:
    try:
        from pimpcs.tracking.store import tracked_run

        barrier.wait(timeout=60)  # all four create the store and the experiment at once
        with tracked_run(uri, "concurrent", f"run{i}", {"i": str(i)}):
            import mlflow

            mlflow.log_metric("m", float(i))
        q.put((i, "ok"))
    except Exception as e:  # reported to the parent, which fails the test
        q.put((i, f"{type(e).__name__}: {e}"))


@pytest.mark.slow
def test_four_processes_start_on_a_new_sqlite_store(tmp_path):
    import mlflow

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    ctx = mp.get_context("spawn")
    barrier, q = ctx.Barrier(N), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(uri, barrier, i, q)) for i in range(N)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=180)
    out = dict(q.get(timeout=5) for _ in range(N))
    assert out == {i: "ok" for i in range(N)}, out
    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("concurrent")
    runs = client.search_runs([exp.experiment_id])
    assert sorted(r.data.metrics["m"] for r in runs) == [0.0, 1.0, 2.0, 3.0]
    assert {r.info.status for r in runs} == {"FINISHED"}
    # the store is sound afterwards: a fresh client opens it and writes
    with_new = mlflow.MlflowClient(uri).create_experiment("after")
    assert with_new
