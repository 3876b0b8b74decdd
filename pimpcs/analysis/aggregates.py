"""Aggregate rows: the runs whose metrics are means over other runs (a sweep's or a study's
parent, a tuning trial), told apart from the controllers' own runs in the MLflow runs table.

Each carries the tag ``row_kind = aggregate`` (a controller's run: ``row_kind =
controller_run``), so ``tags.row_kind = 'controller_run'`` in the runs table's search leaves
only the controllers' runs. A parent's means are never logged under a run's own metric names
(so they never sort among the controllers): ``mean/<metric>`` over every FINISHED run,
``mean_where_defined/<metric>`` with ``runs_defined/<metric>`` where some runs have no value
(no episode landed: no ``landing_time``), per controller ``mean/<controller>/<metric>``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import pandas as pd

from pimpcs.analysis.table_i import controller_label
from pimpcs.simulation.metrics import HEADLINE
from pimpcs.tracking.run_record import AGGREGATE, CONTROLLER_RUN, ROW_KIND

__all__ = ["AGGREGATE", "CONTROLLER_RUN", "ROW_KIND", "is_aggregate", "summary_metrics"]

# the roles of aggregate runs logged before ROW_KIND existed
_AGGREGATE_ROLES = ("sweep_parent", "study_parent", "trial")


def is_aggregate(tags: Mapping[str, str]) -> bool:
    """A parent or trial run (its metrics are means over others'), also one logged before
    :data:`ROW_KIND` existed (by its ``role``)."""
    kind = tags.get(ROW_KIND)
    if kind is not None:
        return kind == AGGREGATE
    return tags.get("role") in _AGGREGATE_ROLES


def rounded(v: float, digits: int = 4) -> float:
    """``v`` to ``digits`` significant digits: how much of a mean the runs table shows."""
    return float(f"{v:.{digits}g}") if math.isfinite(v) else v


def _label(c) -> str:
    return controller_label(c) if str(c).isdigit() else str(c)


def summary_metrics(df: pd.DataFrame) -> dict[str, float]:
    """A sweep parent's metrics from its runs (:func:`pimpcs.analysis.sweep_records.load_runs`):
    the number of FINISHED and other runs (``runs/finished``, ``runs/not_finished``) and, per
    headline metric, the mean over the FINISHED runs (module docstring for the names), to four
    significant digits. A mean with no defined value is not logged."""
    done = df[df.status == "FINISHED"] if "status" in df else df
    out = {"runs/finished": float(len(done)), "runs/not_finished": float(len(df) - len(done))}

    def put(name: str, vals: pd.Series) -> None:
        n = int(vals.notna().sum())
        if n == 0:
            return
        if n == len(vals):
            out[f"mean/{name}"] = rounded(float(vals.mean()))
        else:
            out[f"mean_where_defined/{name}"] = rounded(float(vals.mean()))
            out[f"runs_defined/{name}"] = float(n)

    for k in HEADLINE:
        if k not in done:
            continue
        put(k, done[k])
        if "controller" in done:
            for c, g in done.groupby("controller", dropna=True):
                put(f"{_label(c)}/{k}", g[k])
    return out
