"""MLflow at the edge: store resolution, experiment creation, run lifecycle, flattening.

The default store is SQLite (MLflow 3 refuses the old ``./mlruns`` file store) at an absolute
path; artifacts go to ``mlartifacts/`` beside the database. The experiment is created once by
the parent process before parallel workers start, avoiding creation races.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def resolve_uri(uri: str | None, base: str | os.PathLike | None = None) -> str:
    """``None`` -> ``sqlite:///<base>/mlflow.db``; relative sqlite paths are made absolute."""
    base = Path(base or os.getcwd())
    if uri is None:
        return f"sqlite:///{(base / 'mlflow.db').resolve()}"
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        path = Path(uri[len("sqlite:///") :])
        if not path.is_absolute():
            return f"sqlite:///{(base / path).resolve()}"
    return uri


def artifact_root(uri: str) -> str | None:
    if uri.startswith("sqlite:///"):
        return (Path(uri[len("sqlite:///") :]).parent / "mlartifacts").as_uri()
    return None  # a tracking server decides


def ensure_experiment(uri: str, name: str) -> str:
    """Create (once) or fetch the experiment; returns its id."""
    import mlflow
    from mlflow.exceptions import MlflowException

    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    root = artifact_root(uri)
    try:
        return client.create_experiment(name, artifact_location=f"{root}/{name}" if root else None)
    except MlflowException:  # created concurrently by another process
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def flatten(d: Any, prefix: str = "") -> dict[str, str]:
    """Nested dict/list -> ``{"a.b": "value"}`` for MLflow params (values capped at 500 chars)."""
    out: dict[str, str] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            if str(k).startswith("_"):
                continue
            out |= flatten(v, f"{prefix}{k}.")
        return out
    out[prefix[:-1]] = str(d)[:500]
    return out


@contextlib.contextmanager
def tracked_run(
    uri: str,
    experiment: str,
    run_name: str | None = None,
    tags: dict[str, str] | None = None,
    parent_run_id: str | None = None,
) -> Iterator[Any]:
    """An MLflow run that ends FINISHED, or FAILED with ``failure_reason`` on any exception
    (including KeyboardInterrupt), never left RUNNING."""
    import mlflow

    mlflow.set_tracking_uri(uri)
    exp_id = ensure_experiment(uri, experiment)
    all_tags = dict(tags or {})
    if parent_run_id:
        all_tags["mlflow.parentRunId"] = parent_run_id
    run = mlflow.start_run(experiment_id=exp_id, run_name=run_name, tags=all_tags)
    try:
        yield run
    except BaseException as e:
        reason = f"{type(e).__name__}: {e}"[:5000]
        with contextlib.suppress(Exception):
            mlflow.set_tag("failure_reason", reason)
        mlflow.end_run(status="FAILED" if not isinstance(e, KeyboardInterrupt) else "KILLED")
        raise
    else:
        mlflow.end_run(status="FINISHED")
