"""Concurrent first use of a new SQLite MLflow store: 4 processes at one instant, each then
logging the same dataset at one instant (MLflow's look-up-then-insert of a dataset races)."""

import multiprocessing as mp
import sqlite3

import numpy as np
import pytest

N = 4


def _worker(uri: str, barrier, i: int, q) -> None:
    try:
        from pimpcs.tracking.store import tracked_run

        barrier.wait(timeout=60)  # all four create the store and the experiment at once
        with tracked_run(uri, "concurrent", f"run{i}", {"i": str(i)}):
            import mlflow

            from pimpcs.tracking.races import retry_insert_race

            mlflow.log_metric("m", float(i))
            ds = mlflow.data.from_numpy(np.arange(12.0).reshape(4, 3), name="episodes-same")
            barrier.wait(timeout=60)  # the same dataset, logged by all four at once
            retry_insert_race(mlflow.log_input, ds, context="test")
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
    # one dataset in the experiment, an input of every run
    for r in runs:
        assert [d.dataset.name for d in r.inputs.dataset_inputs] == ["episodes-same"]
    with sqlite3.connect(tmp_path / "mlflow.db") as db:
        (n,) = db.execute("select count(*) from datasets where name = 'episodes-same'").fetchone()
    assert n == 1
    # the store is sound afterwards: a fresh client opens it and writes
    with_new = mlflow.MlflowClient(uri).create_experiment("after")
    assert with_new


# the database's refusal when another run inserted the dataset first, on PostgreSQL (as the
# MLflow server returned it to a job of a shared tuning study)
PG_RACE = (
    "RESOURCE_DOES_NOT_EXIST: BAD_REQUEST: (psycopg.errors.UniqueViolation) duplicate key value"
    ' violates unique constraint "dataset_pk"\nDETAIL:  Key (experiment_id, name, digest)=(2, '
    "episodes-val-n2-seed1, 8d69747d) already exists."
)


def _sqlite_race(tmp_path) -> Exception:
    """SQLite's own refusal of a second row with a dataset's (experiment, name, digest), made
    by inserting the row an MLflow store wrote once more, as MLflow's store raises it."""
    import mlflow
    from mlflow.exceptions import MlflowException

    uri = f"sqlite:///{tmp_path / 'race.db'}"
    client = mlflow.MlflowClient(uri)
    run = client.create_run(client.create_experiment("race"))
    ds = mlflow.data.from_numpy(np.zeros((2, 2)), name="d")
    client.log_inputs(run.info.run_id, [mlflow.entities.DatasetInput(ds._to_mlflow_entity())])
    with sqlite3.connect(tmp_path / "race.db") as db:
        row = db.execute("select * from datasets").fetchone()
        try:
            db.execute(f"insert into datasets values ({','.join('?' * len(row))})",
                       ("other-uuid", *row[1:]))  # fmt: skip
        except sqlite3.IntegrityError as e:
            return MlflowException(str(e))
    raise AssertionError("SQLite accepted a second dataset row with the same key")


# two tuning drivers giving a new experiment its view at once, on PostgreSQL (as the MLflow
# server returned it to the second driver of a shared study: set_experiment_tag's merge)
PG_TAG_RACE = (
    "BAD_REQUEST: (psycopg.errors.UniqueViolation) duplicate key value violates unique "
    'constraint "experiment_tag_pk"\nDETAIL:  Key (key, experiment_id)=(pimpcs.view_columns, 2) '
    "already exists."
)


def _sqlite_tag_race(tmp_path) -> Exception:
    """SQLite's own refusal of a second experiment tag with the same key (the row an MLflow
    store wrote, inserted once more)."""
    import mlflow

    uri = f"sqlite:///{tmp_path / 'tags.db'}"
    client = mlflow.MlflowClient(uri)
    client.set_experiment_tag(client.create_experiment("tags"), "k", "v")
    with sqlite3.connect(tmp_path / "tags.db") as db:
        row = db.execute("select key, value, experiment_id from experiment_tags").fetchone()
        try:
            db.execute("insert into experiment_tags (key, value, experiment_id) values (?,?,?)",
                       row)  # fmt: skip
        except sqlite3.IntegrityError as e:
            return Exception(str(e))
    raise AssertionError("SQLite accepted a second experiment tag with the same key")


def test_a_dataset_another_run_inserted_first_is_logged_on_the_retry(tmp_path):
    from pimpcs.tracking.races import is_insert_race, retry_insert_race

    sqlite_race = _sqlite_race(tmp_path)
    assert is_insert_race(sqlite_race) and is_insert_race(Exception(PG_RACE))
    # the same race on an experiment's tags (set_experiment_tag looks the tag up, then inserts)
    assert is_insert_race(_sqlite_tag_race(tmp_path)) and is_insert_race(Exception(PG_TAG_RACE))
    other = Exception("UNIQUE constraint failed: experiments.name")  # not an idempotent row
    assert not is_insert_race(other) and not is_insert_race(ValueError("boom"))
    assert not is_insert_race(Exception("Duplicate entry 'x' for key 'experiments.name'"))
    assert is_insert_race(Exception("Duplicate entry '2-k' for key 'experiment_tags.PRIMARY'"))
    calls = []

    def refused_once(x, y=0):
        calls.append(x)
        if len(calls) == 1:
            raise sqlite_race
        return x + y

    assert retry_insert_race(refused_once, 2, y=3) == 5 and calls == [2, 2]

    def always(e):
        def f():
            calls.append("x")
            raise e

        return f

    calls.clear()
    with pytest.raises(Exception, match="dataset_pk"):
        retry_insert_race(always(Exception(PG_RACE)), attempts=3)
    assert calls == ["x"] * 3  # three tries, then the error
    calls.clear()
    with pytest.raises(ValueError):
        retry_insert_race(always(ValueError("boom")))
    assert calls == ["x"]  # any other error at once
