"""What an MLflow run shows, decided in one place: which settings are parameters and which are
launch bookkeeping, which metrics are logged, the run's description, and the experiment's
default view of the runs table.

- **Parameters** are the settings that define the experiment (the plant, the data, the loss
  set and its forms, the weights, the network, the training, the evaluation): what a
  comparison varies. **Launch settings** (where the caches and the store are, how many
  workers, the backend, the run's name) change no result: they are tags under
  ``pimpcs.launch.``, beside the process bookkeeping under ``pimpcs.process.`` (see
  :func:`pimpcs.tracking.store.process_tags`), so the Compare view's plots default to
  what was varied.
- **Metrics**: a metric whose value is undefined (NaN: e.g. the landing time of a scenario in
  which no episode landed) is not logged; MLflow would show ``NaN`` and sort it as a number.
  The headline names (``HEADLINE``) are the only ones without a prefix.
- **The runs view**: MLflow 3 opens an experiment on its GenAI page unless the URL says
  ``workflowType=machine_learning``; its runs table shows the columns of a *shared view*, an
  experiment tag ``mlflow.sharedViewState.<key>`` holding the view's JSON, opened by
  ``?viewStateShareKey=<key>``. :func:`view_state` is pimpcs's view: the headline columns,
  sorted by the suite's success rate.
"""

from __future__ import annotations

import json
import math
import shlex
from collections.abc import Iterable, Mapping
from typing import Any

from pimpcs.simulation.metrics import HEADLINE

LAUNCH_PREFIX = "pimpcs.launch."
# Settings that say how and where a run was launched, not what it computed (flattened keys;
# a key matches itself and everything under it).
LAUNCH_KEYS = (
    "cache_dir",
    "tracking",
    "n_jobs",
    "backend",
    "ray_address",
    "run_name",
    "ensemble_seeds",
    "ensemble_controllers",
    "train.threads",
    "eval.plots",
)
VIEW_KEY = "pimpcs"  # ?viewStateShareKey=pimpcs
VIEW_TAG = f"mlflow.sharedViewState.{VIEW_KEY}"
# the tags a run table shows beside the headline metrics
VIEW_TAGS = ("controller", "loss_set", "loss_forms", "seed", "system")


def is_launch_key(key: str) -> bool:
    return any(key == k or key.startswith(f"{k}.") for k in LAUNCH_KEYS)


def split_settings(flat: Mapping[str, str]) -> tuple[dict[str, str], dict[str, str]]:
    """Flattened settings -> ``(parameters, launch tags)``; the tags under ``LAUNCH_PREFIX``."""
    params = {k: v for k, v in flat.items() if not is_launch_key(k)}
    tags = {f"{LAUNCH_PREFIX}{k}": v for k, v in flat.items() if is_launch_key(k)}
    return params, tags


def defined(metrics: Mapping[str, Any]) -> dict[str, float]:
    """The metrics with a finite value, as floats (an undefined one is not logged)."""
    out = {}
    for k, v in metrics.items():
        f = float(v)
        if math.isfinite(f):
            out[k] = f
    return out


def command_line(overrides: Iterable[str], module: str = "pimpcs") -> str:
    """The command that reproduces a run: ``python -m pimpcs <overrides>`` (shell-quoted)."""
    return " ".join(["python -m", module, *(shlex.quote(o) for o in overrides)])


def _fmt(v: float | None) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.4g}"


# metrics that no evaluation split computes (the fit, the training, the data, the clock)
_NOT_EVALUATION = ("train/", "data/", "model/", "timing/", "latency/", "dagger/", "diag/")


def by_split(metrics: Mapping[str, float]) -> dict[str | None, dict[str, float]]:
    """The metrics by the split whose episodes they were computed on: ``"val"`` (``val/``),
    ``"test"`` (the rest of the evaluation) and ``None`` (training, data, timing, the fit of P),
    so that each is logged linked to its dataset."""
    out: dict[str | None, dict[str, float]] = {"test": {}, "val": {}, None: {}}
    for k, v in metrics.items():
        if k.startswith("val/"):
            out["val"][k] = v
        elif k.startswith(_NOT_EVALUATION) or k.startswith("lyapunov/fit_"):
            out[None][k] = v
        else:
            out["test"][k] = v
    return out


def run_description(
    title: str, what: str, overrides: Iterable[str], metrics: Mapping[str, float]
) -> str:
    """A run's description (markdown, the ``mlflow.note.content`` tag): what was run, the
    command that reproduces it, and its headline figures (test split)."""
    rows = "\n".join(f"| `{k}` | {_fmt(metrics.get(k))} |" for k in HEADLINE)
    return (
        f"**{title}**: {what}\n\n"
        f"Reproduce (from the launch directory):\n\n```\n{command_line(overrides)}\n```\n\n"
        f"Headline figures (test split; `n/a`: undefined, not logged):\n\n"
        f"| metric | value |\n|---|---|\n{rows}\n"
    )


def experiment_description(name: str) -> str:
    return (
        f"pimpcs experiment `{name}`: neural surrogates of the MPC expert, one run per trained "
        "controller (tags `controller`, `loss_set`, `seed`), sweeps as parent runs (`role = "
        "sweep_parent`) with Table I in their description. Headline metrics (test split) are "
        f"the unprefixed ones: {', '.join(f'`{k}`' for k in HEADLINE)}; per scenario under "
        "`<scenario>/`, validation under `val/`, the expert under `mpc/`. Launch settings and "
        "process bookkeeping are tags under `pimpcs.`. Open the runs table with "
        f"`?workflowType=machine_learning&viewStateShareKey={VIEW_KEY}` (`python -m pimpcs.ui`)."
    )


def view_state() -> str:
    """The runs table pimpcs opens on (the JSON of an MLflow shared view): the headline metric
    columns and the identifying tags, sorted by the suite's success rate, best first."""
    cols = [f"metrics.`{k}`" for k in HEADLINE] + [f"tags.`{t}`" for t in VIEW_TAGS]
    return json.dumps(
        {
            "orderByKey": "metrics.`suite_success_rate`",
            "orderByAsc": False,
            "selectedColumns": ["attributes.`Run Name`", "attributes.`Created`", *cols],
        }
    )


def runs_view_url(base: str, experiment_id: str) -> str:
    """The MLflow UI address of an experiment's runs table in pimpcs's view."""
    return (
        f"{base.rstrip('/')}/#/experiments/{experiment_id}/runs"
        f"?workflowType=machine_learning&viewStateShareKey={VIEW_KEY}"
    )
