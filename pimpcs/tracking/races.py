"""Two processes inserting the same row of an MLflow store at once, and the retry that absorbs it.

MLflow writes some rows by looking them up and inserting them when missing, in a transaction
that does not expect a concurrent insert: ``log_inputs`` (a dataset: two runs of one experiment
logging the same D or the same test episodes at one moment) and ``set_experiment_tag`` (a
``merge``: two tuning drivers giving a new experiment its view). The second writer gets a
unique-key violation from the database and its run or sweep failed. The transaction is rolled
back, and on a second try the row exists (a dataset is then found, a tag updated): both calls
are idempotent, so repeating them on exactly that refusal is safe.
"""

from __future__ import annotations

from typing import Any

# the tables whose rows MLflow inserts after a look-up, as each database names the violation
_RACES = {
    "datasets": ("dataset_pk", "unique constraint failed: datasets"),
    "experiment_tags": ("experiment_tag_pk", "unique constraint failed: experiment_tags"),
}
_MYSQL = "duplicate entry"  # MySQL names the key, with the table in the statement


def is_insert_race(e: BaseException) -> bool:
    """``e`` is the database's refusal of a dataset or experiment tag another process inserted
    first (PostgreSQL's constraint, SQLite's table, MySQL's duplicate entry in that table)."""
    text = str(e).lower()
    return any(
        any(m in text for m in markers) or (_MYSQL in text and table in text)
        for table, markers in _RACES.items()
    )


def retry_insert_race(call: Any, *args: Any, attempts: int = 3, **kwargs: Any) -> Any:
    """``call(*args, **kwargs)`` (``mlflow.log_input``, ``mlflow.log_metrics`` with a dataset:
    MLflow logs the metrics' inputs before the metrics themselves, so a refused call logged
    nothing; ``MlflowClient.set_experiment_tag``), repeated while it fails with
    :func:`is_insert_race`, at most ``attempts`` times in all."""
    for _ in range(attempts - 1):
        try:
            return call(*args, **kwargs)
        except Exception as e:
            if not is_insert_race(e):
                raise
    return call(*args, **kwargs)
