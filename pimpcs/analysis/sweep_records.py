"""A sweep's records read back from the MLflow tracking store for the report: its child runs
as a frame (:func:`load_runs`), each run's per-episode ``outcomes.json`` (:func:`load_outcomes`)
and the baselines its parent logged (:func:`load_baselines`).

Errors are ``SystemExit`` messages prefixed ``pimpcs.analysis.report:``, the report's name (its
command line, :mod:`pimpcs.cli.report`, prints them without it).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from unittest import mock

import pandas as pd

from pimpcs.analysis.aggregates import is_aggregate
from pimpcs.analysis.paired import OUTCOMES
from pimpcs.analysis.table_i import controller_number_of

TAGS = ("cell", "dose_factor", "dose_weight", "loss_forms", "l2_scaling", "trained_on", "held_out")


def load_runs(
    uri: str, experiment: str, sweep_id: str | None = None, tags: tuple[str, ...] = TAGS
) -> tuple[pd.DataFrame, str, str | None]:
    """Child runs of the sweep as a frame (one row per run); returns (frame, sweep_id, parent).
    Besides the controller tags, each of ``tags`` a run carries is a column."""
    # mlflow is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise SystemExit(f"pimpcs.analysis.report: no experiment {experiment!r} in {uri}")
    parents = client.search_runs(
        [exp.experiment_id],
        "tags.role = 'sweep_parent'",
        order_by=["attributes.start_time DESC"],
        max_results=1000,
    )
    if sweep_id is None:
        if not parents:
            raise SystemExit(f"pimpcs.analysis.report: no sweep found in experiment {experiment!r}")
        sweep_id = parents[0].data.tags["sweep_id"]
    parent = next((p.info.run_id for p in parents if p.data.tags.get("sweep_id") == sweep_id), None)
    runs = client.search_runs(
        [exp.experiment_id], f"tags.sweep_id = '{sweep_id}'", max_results=5000
    )
    rows, tag_names = [], set()
    for r in runs:
        if is_aggregate(r.data.tags):  # the sweep's parent: its means, not a controller's run
            continue
        tag_names |= {k for k in r.data.tags if not k.startswith(("mlflow.", "pimpcs.process"))}
        row = {
            "run_id": r.info.run_id,
            "status": r.info.status,
            # "no7" (older runs: "7") read as the row's number, the report's key
            "controller": controller_number_of(r.data.tags.get("controller")),
            "seed": r.data.tags.get("seed"),
            "loss_set": r.data.tags.get("loss_set"),
            "aux": r.data.tags.get("aux"),
        }
        row |= {k: r.data.tags[k] for k in tags if k in r.data.tags}
        row |= {k: v for k, v in r.data.metrics.items()}
        rows.append(row)
    df = pd.DataFrame(rows)
    if not rows:
        raise SystemExit(f"pimpcs.analysis.report: sweep {sweep_id} has no runs")
    df.attrs["tags"] = sorted(tag_names)  # every tag its runs carry (--by checks against them)
    return df, sweep_id, parent


def load_outcomes(uri: str, run_ids: list[str]) -> dict[str, dict | None]:
    """Each run's ``outcomes.json`` (None for a run that has none: logged before it existed)."""
    import mlflow

    client = mlflow.MlflowClient(uri)
    out: dict[str, dict | None] = {}
    quiet = {"MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}  # one bar per run otherwise
    with tempfile.TemporaryDirectory() as tmp, mock.patch.dict(os.environ, quiet):
        for rid in run_ids:
            if OUTCOMES not in {a.path for a in client.list_artifacts(rid)}:
                out[rid] = None
                continue
            out[rid] = json.loads(Path(client.download_artifacts(rid, OUTCOMES, tmp)).read_text())
    return out


BASELINES = "baselines.json"  # the sweep parent's artifact: the baselines on the test split


def load_baselines(uri: str, parent: str | None) -> dict[str, dict[str, dict[str, float]]]:
    """``{baseline: {scenario: {metric: value}}}`` from the parent's artifact ``baselines.json``
    (older sweeps: its ``baseline/<baseline>/<scenario>/<metric>`` metrics)."""
    import mlflow

    if parent is None:
        return {}
    client = mlflow.MlflowClient(uri)
    if BASELINES in {a.path for a in client.list_artifacts(parent)}:
        with tempfile.TemporaryDirectory() as tmp:
            return json.loads(Path(client.download_artifacts(parent, BASELINES, tmp)).read_text())
    out: dict[str, dict[str, dict[str, float]]] = {}
    for k, v in client.get_run(parent).data.metrics.items():
        parts = k.split("/")
        if len(parts) == 4 and parts[0] == "baseline":
            out.setdefault(parts[1], {}).setdefault(parts[2], {})[parts[3]] = v
    return out
