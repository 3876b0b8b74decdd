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
  sorted by the suite's success rate, and a chart view that opens on the same metrics
  (:func:`view_charts`).
"""

from __future__ import annotations

import json
import math
import shlex
import time
from collections.abc import Iterable, Mapping
from typing import Any

from pimpcs.simulation.metrics import HEADLINE
from pimpcs.tracking.races import retry_insert_race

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
VIEW_PREFIX = "mlflow.sharedViewState."  # MLflow's saved (and shared) views of the runs table
VIEW_TAG = f"{VIEW_PREFIX}{VIEW_KEY}"
# a tuning experiment's objectives and search space (its view's columns), JSON
VIEW_COLUMNS_TAG = "pimpcs.view_columns"
# the tag that tells a controller's run from an aggregate row (pimpcs.analysis.aggregates)
ROW_KIND, CONTROLLER_RUN, AGGREGATE = "row_kind", "controller_run", "aggregate"
# the tags a run table shows beside the headline metrics
VIEW_TAGS = ("controller", "loss_set", "loss_forms", "seed", "system", "peer")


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


# metrics of the training on D (its size, the epochs, the aggregation rounds that grew it)
_TRAINING = ("train/", "data/", "dagger/")
# metrics that no dataset computes (the network, the clock, the fit of P)
_NOT_EVALUATION = ("model/", "timing/", "latency/", "diag/")


def by_split(metrics: Mapping[str, float]) -> dict[str | None, dict[str, float]]:
    """The metrics by the dataset they were computed on: ``"val"`` (``val/``), ``"test"``
    (the rest of the evaluation), ``"train"`` (the training on D: ``train/``, ``data/``,
    ``dagger/``) and ``None`` (the network, timing, the fit of P), so that each is logged
    linked to its dataset (the model page's "Datasets used" lists D and the episodes)."""
    out: dict[str | None, dict[str, float]] = {"test": {}, "val": {}, "train": {}, None: {}}
    for k, v in metrics.items():
        if k.startswith("val/"):
            out["val"][k] = v
        elif k.startswith(_TRAINING):
            out["train"][k] = v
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


# The kinds of experiment pimpcs makes, each with its runs view (the experiment tag KIND_TAG
# says which; a sweep, a study or a peer run sets it, a plain run keeps it)
KIND_TAG = "pimpcs.kind"
KINDS = ("ablation", "dose", "data_efficiency", "tuning", "peers")
# the suite, then apart where the MPC lands >= 0.9 and beyond the expert
_SUITE = (
    "suite_success_rate",
    "suite_safe_rate",
    "suite_success_rate_expert_solved",
    "suite_success_rate_beyond_expert",
)
_NOMINAL = ("success_rate", "safe_rate", "landing_time", "tracking_error")


def _kind_columns(
    kind: str, objectives: tuple[str, ...] = (), params: tuple[str, ...] = ()
) -> dict[str, Any]:
    """What each kind's view shows: metric, parameter and tag columns (in this order), the
    sort column (best first), and the parameters the kind varies (its chart view's
    parallel-coordinates axes; none where they are not known here)."""
    if kind == "tuning":
        objs = objectives or ("val/success_rate", "val/safe_rate")
        return {
            "metrics": (*objs, *(f"best/{o}" for o in objs), "trials_complete"),
            "params": ("optuna_trial", *params),
            "tags": ("role", ROW_KIND, "optuna_study"),
            "sort": objs[0],
            "varied": params,  # the search space
        }
    if kind == "dose":
        return {
            "metrics": (*_NOMINAL[:2], *_SUITE, *_NOMINAL[2:]),
            "params": (),
            "tags": (
                "cell",
                "dose_factor",
                "dose_weight",
                "controller",
                "loss_forms",
                "seed",
                ROW_KIND,
            ),  # fmt: skip
            "sort": "success_rate",
            "varied": (),  # the weight's parameter is named by the experiment (dose_factor)
        }
    if kind == "data_efficiency":
        return {
            "metrics": (*_NOMINAL[:2], *_SUITE, "data/n_tuples", *_NOMINAL[2:]),
            "params": ("data.trajectories",),
            "tags": ("cell", "controller", "seed", ROW_KIND),
            "sort": "success_rate",
            "varied": ("data.trajectories", "controller"),
        }
    if kind == "peers":
        return {
            "metrics": (*_SUITE, *_NOMINAL),
            "params": (),
            "tags": ("peer", "controller", "seed", "system", ROW_KIND),
            "sort": "suite_success_rate",
            "varied": (),  # the peer is a tag
        }
    return {  # an ablation (the default)
        "metrics": (*_SUITE, *[k for k in HEADLINE if k not in _SUITE]),
        "params": (),
        "tags": (*VIEW_TAGS, ROW_KIND),
        "sort": "suite_success_rate",
        "varied": ("controller",),
    }


def _col(kind: str, name: str) -> str:
    return f"{kind}.`{name}`"


def _width(name: str) -> int:
    """A column wide enough for its header (MLflow cuts a long one with an ellipsis)."""
    return max(110, 8 * len(name) + 40)


CHART_SECTION = "Headline metrics"  # the name of the chart view's first section


def _card(uuid: str, chart_type: str, **data: Any) -> dict[str, Any]:
    """One chart of the chart view's first section, in the fields of MLflow's chart cards
    (``RunsChartsCardConfig``): set by pimpcs, not generated by MLflow."""
    return {
        "uuid": f"{VIEW_KEY}-{uuid}",
        "type": chart_type,
        "metricSectionId": VIEW_KEY,
        "isGenerated": False,
        "deleted": False,
        **data,
    }


def view_charts(c: Mapping[str, Any]) -> dict[str, Any]:
    """The chart view (the runs table's "Chart" toggle) of a kind's columns ``c``
    (:func:`_kind_columns`), as MLflow's ``compareRunCharts`` and ``compareRunSections``: a
    first section, open, with a bar chart per metric column in the columns' order, then a
    parallel-coordinates chart of the parameters the kind varies against its sort metric
    (every run that has them). MLflow adds a chart for each other metric, in sections of
    its own after this one (``isAccordionReordered`` keeps this one first)."""
    charts = [_card(k, "BAR", metricKey=k, displayName=k) for k in c["metrics"]]
    if c["varied"]:
        charts.append(
            _card(
                "parallel",
                "PARALLEL",
                selectedParams=list(c["varied"]),
                selectedMetrics=[c["sort"]],
                showAllRuns=True,
            )
        )
    section = {
        "uuid": VIEW_KEY,
        "name": CHART_SECTION,
        "display": True,  # open
        "isReordered": True,
        "isGenerated": False,
        "deleted": False,
    }
    return {
        "compareRunCharts": charts,
        "compareRunSections": [section],
        "isAccordionReordered": True,
    }


def view_state(
    kind: str = "ablation",
    objectives: tuple[str, ...] = (),
    controller_runs_only: bool = False,
    params: tuple[str, ...] = (),
) -> dict[str, Any]:
    """The runs table pimpcs opens on for ``kind`` (:data:`KINDS`; the state of an MLflow
    shared view): the run name, then the kind's headline metric columns, its parameters and
    its identifying tags, in that order and wide enough for their headers, sorted by its
    headline metric, best first; its chart view opens on those metrics
    (:func:`view_charts`). ``controller_runs_only``: the aggregate rows (parents, trials)
    filtered out."""
    c = _kind_columns(kind, objectives, params)
    cols = [
        *(_col("metrics", k) for k in c["metrics"]),
        *(_col("params", k) for k in c["params"]),
        *(_col("tags", k) for k in c["tags"]),
    ]
    first = ["attributes.`Run Name`"]
    state: dict[str, Any] = {
        "orderByKey": _col("metrics", c["sort"]),
        "orderByAsc": False,
        "selectedColumns": [*first, *cols, "attributes.`Created`"],
        "columnOrder": [*first, *cols, "attributes.`Created`"],
        "columnWidths": {col: _width(col.split("`")[1]) for col in cols},
        "hideEmptyCharts": True,
        **view_charts(c),
    }
    if controller_runs_only:
        state["searchFilter"] = f"tags.{ROW_KIND} = '{CONTROLLER_RUN}'"
    return state


VIEW_NAMES = {
    VIEW_KEY: "pimpcs: {kind}",
    f"{VIEW_KEY}-runs": "pimpcs: {kind}, controller runs only",
}


def view_tags(
    kind: str = "ablation",
    objectives: tuple[str, ...] = (),
    created_ms: int = 0,
    params: tuple[str, ...] = (),
) -> dict[str, str]:
    """The experiment tags of pimpcs's saved views (MLflow's ``mlflow.sharedViewState.<key>``
    in its saved-view form ``{name, createdAt, updatedAt, state}``, so the runs page's "Views"
    menu lists them by name and ``?viewStateShareKey=<key>`` opens them): ``pimpcs`` (every
    row) and ``pimpcs-runs`` (the controllers' runs only)."""
    out = {}
    for key, name in VIEW_NAMES.items():
        state = view_state(kind, objectives, key != VIEW_KEY, params)
        out[f"{VIEW_PREFIX}{key}"] = json.dumps(
            {
                "name": name.format(kind=kind.replace("_", " ")),
                "createdAt": created_ms,
                "updatedAt": created_ms,
                "state": json.dumps(state),
            }
        )
    return out


def same_view(a: str | None, b: str) -> bool:
    """Two saved-view tag values that show the same (their times aside)."""
    try:
        ja, jb = json.loads(a or ""), json.loads(b)
    except ValueError:
        return False
    if not isinstance(ja, dict):
        return False
    return (ja.get("name"), ja.get("state")) == (jb.get("name"), jb.get("state"))


def sweep_kind(tags: Mapping[str, Any], overrides: Iterable[str]) -> str:
    """The kind of experiment a sweep makes, from its run tags and overrides: a dose-response
    (``dose_factor``), a data-efficiency study (``data.trajectories`` varied, or cells without
    a dose), else an ablation."""
    keys = {str(o).split("=")[0].lstrip("+~") for o in overrides}
    if "dose_factor" in tags:
        return "dose"
    if "data.trajectories" in keys or "cell" in tags:
        return "data_efficiency"
    return "ablation"


def set_view(
    uri: str,
    experiment_id: str,
    kind: str,
    objectives: tuple[str, ...] = (),
    params: tuple[str, ...] = (),
) -> None:
    """Give the experiment the runs views of ``kind`` (tuning: with the study's objectives
    and search-space parameters as columns) and record the kind and the columns, so that the
    runs that follow keep them (:func:`pimpcs.tracking.store.ensure_experiment`)."""
    # mlflow is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    import mlflow

    client = mlflow.MlflowClient(uri)
    tags = client.get_experiment(experiment_id).tags
    want = {
        KIND_TAG: kind,
        VIEW_COLUMNS_TAG: json.dumps({"objectives": list(objectives), "params": list(params)}),
        **view_tags(kind, objectives, int(time.time() * 1000), params),
    }
    for k, v in changed_tags(tags, want).items():  # two drivers may give a new study its view
        retry_insert_race(client.set_experiment_tag, experiment_id, k, v)


def view_columns(tags: Mapping[str, str]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(objectives, params)`` an experiment's view was given (:func:`set_view`)."""
    try:
        d = json.loads(tags.get(VIEW_COLUMNS_TAG, "{}"))
    except ValueError:
        d = {}
    return tuple(d.get("objectives", ())), tuple(d.get("params", ()))


def changed_tags(have: Mapping[str, str], want: Mapping[str, str]) -> dict[str, str]:
    """The tags of ``want`` that ``have`` lacks or holds otherwise (a saved view that shows
    the same, saved at another time, is kept)."""
    return {
        k: v
        for k, v in want.items()
        if have.get(k) != v and not (k.startswith(VIEW_PREFIX) and same_view(have.get(k), v))
    }


def runs_view_url(base: str, experiment_id: str) -> str:
    """The MLflow UI address of an experiment's runs table in pimpcs's view."""
    return (
        f"{base.rstrip('/')}/#/experiments/{experiment_id}/runs"
        f"?workflowType=machine_learning&viewStateShareKey={VIEW_KEY}"
    )
