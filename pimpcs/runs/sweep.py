"""Hydra multirun support: one MLflow parent run per sweep, shared artifacts computed once.

:class:`MLflowSweepCallback` runs in the launching process. Before any job starts it creates
the MLflow experiment and a parent run, writes their ids to ``<sweep dir>/mlflow_parent.json``
(each job reads it, tags itself with ``sweep_id`` and nests under the parent), and fills the
artifact cache (dataset D, P, MPC reference rollouts) so parallel jobs only load them. At the
end it writes the ablation report to the parent run (one Table I per ``cell`` tag, if the
runs carry one). A sweep killed midway leaves the parent run KILLED, not RUNNING: SIGINT/SIGTERM
become ``SystemExit`` (so the ``atexit`` hook runs; on a default SIGTERM it would not), the hook
also closes the jobs' runs whose processes joblib killed, and after a SIGKILL the parent run's
``host``/``pid`` tags let the next run close it.
"""

from __future__ import annotations

import atexit
import json
import logging
import sys
import time
import uuid
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

from pimpcs.config import build_spec
from pimpcs.tracking.store import close_stale_runs, ensure_experiment, process_tags, resolve_uri
from pimpcs.util import interrupts
from pimpcs.util.cache import ArtifactCache

log = logging.getLogger(__name__)


class MLflowSweepCallback(Callback):
    def __init__(self, report: bool = True, prewarm: bool = True) -> None:
        self.report = report
        self.prewarm = prewarm
        self.uri: str | None = None
        self.run_id: str | None = None
        self.sweep_id: str | None = None
        self.exp_id: str | None = None
        self._handlers: dict[int, object] = {}

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        # casadi, cvxpy, joblib, mlflow, pandas, scipy and torch are imported where used: a
        # command's config check and --help run without them (docs/development.md, Imports)
        import mlflow

        _joblib_sequential_progress_fix()

        from pimpcs.analysis.aggregates import AGGREGATE, ROW_KIND
        from pimpcs.tracking.run_record import set_view, split_settings, sweep_kind

        if not config.tracking.enabled:
            return
        self._handlers = interrupts.install_exit_handlers()  # so that atexit runs on SIGTERM
        self.uri = resolve_uri(config.tracking.uri)
        exp_id = self.exp_id = ensure_experiment(self.uri, config.tracking.experiment)
        overrides = list(config.hydra.overrides.task)
        # the experiment's runs view for what this sweep is (ablation, dose, data efficiency)
        set_view(self.uri, exp_id, sweep_kind(config.tracking.get("tags") or {}, overrides))
        self.sweep_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
        client = mlflow.MlflowClient(self.uri)
        run = client.create_run(
            exp_id,
            run_name=f"sweep-{self.sweep_id}",
            tags={
                "sweep_id": self.sweep_id,
                "role": "sweep_parent",
                ROW_KIND: AGGREGATE,  # its metrics are means over its runs (filterable apart)
                **process_tags(),
            },
        )
        self.run_id = run.info.run_id
        atexit.register(self._end_if_open, "KILLED")
        self._description = sweep_description(self.sweep_id, overrides)
        self._overrides = overrides
        # the sweep's overrides (its varied factors and fixed settings) as parameters
        params, launch = split_settings(sweep_params(overrides))  # launch settings: tags
        client.log_batch(
            self.run_id,
            params=[mlflow.entities.Param(k, v[:6000]) for k, v in params.items()],
            tags=[
                mlflow.entities.RunTag(k, v)
                for k, v in {**launch, "mlflow.note.content": self._description}.items()
            ],
        )
        sweep_dir = Path(to_absolute_path(config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        (sweep_dir / "mlflow_parent.json").write_text(
            json.dumps({"run_id": self.run_id, "sweep_id": self.sweep_id, "uri": self.uri})
        )
        log.info("sweep %s: MLflow parent run %s in %s", self.sweep_id, self.run_id, self.uri)
        if self.prewarm:
            try:
                from pimpcs.analysis.summaries import SCENARIO_COLUMNS
                from pimpcs.analysis.sweep_records import BASELINES

                with interrupts.worker_watchdog():  # its rollout workers die with this process
                    base = prewarm(config)
                # an artifact, not ~140 one-point metrics crowding the parent's charts
                client.log_dict(
                    self.run_id,
                    {
                        b: {
                            sc: {k: v for k, v in mm.items() if k in SCENARIO_COLUMNS and v == v}
                            for sc, mm in per.items()
                        }  # what the report's scenario tables show; NaN: undefined, left out
                        for b, per in base.items()
                    },
                    BASELINES,
                )
            except Exception as e:  # a bad base config: each job will report it too
                log.warning("prewarm skipped: %s", e)

    def _end_if_open(self, status: str, signum: int | None = None) -> None:
        """atexit (or a sweep unwound by a signal): close the parent run, and the runs of the jobs
        that were killed with the sweep (their processes are gone; live jobs end their own)."""
        if self.run_id is None:
            return
        import mlflow

        client = mlflow.MlflowClient(self.uri)
        signum = interrupts.last_signal if signum is None else signum
        if client.get_run(self.run_id).info.status == "RUNNING":
            if signum is not None:
                reason = f"interrupted by {interrupts.signal_name(signum)}"
                client.set_tag(self.run_id, "failure_reason", reason)
            client.set_terminated(self.run_id, status)
        if self.exp_id is None:
            return
        jobs = f"attributes.status = 'RUNNING' and tags.sweep_id = '{self.sweep_id}'"
        t_end = time.monotonic() + 3.0  # joblib has just SIGKILLed its workers: let them go
        while True:
            close_stale_runs(self.uri, self.exp_id)
            left = client.search_runs([self.exp_id], jobs, max_results=100)
            if not left or time.monotonic() > t_end:
                break
            time.sleep(0.2)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        if self.run_id is None:
            return
        import mlflow

        # Hydra calls this from a `finally`: a sweep stopped by a signal (here, or in a job that
        # exited 130/143) is being unwound; it gets no report and ends KILLED, with its jobs.
        signum = interrupts.stopping_signal(sys.exc_info()[1])
        if signum is not None:
            self._end_if_open("KILLED", signum)
            self.run_id = None
            interrupts.restore_handlers(self._handlers)
            return
        client = mlflow.MlflowClient(self.uri)
        error = sys.exc_info()[1]
        if error is not None:  # the sweep itself failed (launcher, sweeper): no report
            client.set_tag(self.run_id, "failure_reason", f"{type(error).__name__}: {error}")
            client.set_terminated(self.run_id, "FAILED")
            self.run_id = None
            interrupts.restore_handlers(self._handlers)
            return
        status = "FINISHED"
        self._log_summary(client, config)
        if self.report:
            from pimpcs.analysis.report import build_report

            out = Path(to_absolute_path(config.hydra.sweep.dir)) / "report"
            try:
                # one Table I per cell where the runs carry a `cell` tag, else the plain one
                rep = build_report(
                    self.uri, config.tracking.experiment, self.sweep_id, out, by="cell"
                )
                for f in rep.files:
                    client.log_artifact(self.run_id, str(f), "report")
                note = parent_description(
                    self._description, rep, self.exp_id, self.run_id, self._overrides
                )
                client.set_tag(self.run_id, "mlflow.note.content", note)
                log.info(
                    "ablation report for sweep %s written to %s and logged to run %s",
                    self.sweep_id,
                    out,
                    self.run_id,
                )
                print(rep.markdown)
            except (Exception, SystemExit) as e:  # no runs: SystemExit from load_runs
                log.error("report failed: %s", e)
                client.set_tag(self.run_id, "failure_reason", f"report: {e}")
                status = "FAILED"
        client.set_terminated(self.run_id, status)
        self.run_id = None
        interrupts.restore_handlers(self._handlers)  # a signal until here still ends the parent run

    def _log_summary(self, client, config: DictConfig) -> None:
        """Counts and per-controller means of the jobs' metrics on the parent run."""
        import mlflow

        from pimpcs.analysis.aggregates import summary_metrics
        from pimpcs.analysis.sweep_records import load_runs

        try:
            df, _, _ = load_runs(self.uri, config.tracking.experiment, self.sweep_id)
        except SystemExit as e:  # no runs: nothing to summarise (the report says so too)
            log.warning("no summary metrics: %s", e)
            return
        now = int(time.time() * 1000)
        metrics = [mlflow.entities.Metric(k, v, now, 0) for k, v in summary_metrics(df).items()]
        client.log_batch(self.run_id, metrics=metrics)


def _joblib_sequential_progress_fix() -> None:
    """joblib 1.6 runs a one-worker launcher's jobs in this process; with ``verbose`` on, a job
    that ends by an exception after the first one finished (a signal: SystemExit(143)) makes
    its progress line read ``_pre_dispatch_amount``, which only the parallel path sets, and the
    AttributeError replaces the exit code with 1 and a traceback. A class-level default of 0
    (what the parallel path computes for a spent queue) keeps the exit code; the parallel path
    sets its own per instance. Written by hand: joblib has no option for it."""
    from joblib import Parallel

    if not hasattr(Parallel, "_pre_dispatch_amount"):
        Parallel._pre_dispatch_amount = 0


def sweep_params(overrides: list[str]) -> dict[str, str]:
    """``key=value`` overrides of a sweep (``controller=no1,no2``) -> ``{key: value}``."""
    out = {}
    for o in overrides:
        k, _, v = o.partition("=")
        out[k.lstrip("+~")] = v
    return out


def sweep_description(sweep_id: str, overrides: list[str]) -> str:
    """The parent run's description before its report: what the sweep ran, what its metrics
    are and how to run it again."""
    from pimpcs.tracking.run_record import command_line

    return (
        f"**Sweep {sweep_id}**: one child run per job (`row_kind = controller_run`); this "
        "run is their aggregate (`row_kind = aggregate`): `mean/<metric>` over the FINISHED "
        "runs, `mean/<controller>/<metric>` per controller, `mean_where_defined/<metric>` (with "
        "`runs_defined/<metric>`) where some runs have no value. `success_rate`, `safe_rate`, "
        "`landing_time`, `tracking_error` are the nominal scenario's (test split), `suite_...` "
        "every scenario's.\n\n"
        f"Reproduce (from the launch directory):\n\n```\n"
        f"{command_line(['-m', *overrides])}\n```\n"
    )


# MLflow's limit on a tag's value (mlflow.utils.validation.MAX_TAG_VAL_LENGTH: 8,000), with room
DESCRIPTION_LIMIT = 7900


def artifact_link(experiment_id: str | None, run_id: str | None, path: str) -> str:
    """A markdown link to a run's artifact in the MLflow UI (relative: the same server)."""
    if experiment_id is None or run_id is None:
        return f"`{path}`"
    return f"[`{path}`](#/experiments/{experiment_id}/runs/{run_id}/artifacts/{path})"


def _rate(v: float) -> str:
    return "n/a" if v != v else f"{v:.2f}"


def table_i_line(table, cell: str | None = None) -> str:
    """Table I in one line: the controllers by nominal success rate, best first, with their
    safe rate (means over seeds, test split)."""
    from pimpcs.analysis.table_i import controller_label

    t = table if cell is None else table[table.cell == cell]
    t = t.sort_values(["success_rate", "safe_rate"], ascending=False, na_position="last")
    parts = [
        f"{controller_label(c) if str(c).isdigit() else c} {_rate(r)} (safe {_rate(f)})"
        for c, r, f in zip(t.controller, t.success_rate, t.safe_rate)
    ]
    return " > ".join(parts) if parts else "no runs"


def parent_description(
    description: str,
    rep,
    experiment_id: str | None,
    run_id: str | None,
    overrides: list[str],
    limit: int = DESCRIPTION_LIMIT,
) -> str:
    """The sweep parent's description, within MLflow's tag limit: the verdicts first (the
    paper's conclusions on the nominal scenario, per cell where the sweep has cells), Table I
    in one line, the link to the full report (the artifact ``report/table_I.md``), then what
    the sweep is and its command, then as much of the report as fits."""
    full = artifact_link(experiment_id, run_id, "report/table_I.md")
    cells = [None]
    if "cell" in rep.table and rep.table.cell.notna().any():
        cells = list(dict.fromkeys(rep.table.cell))
    head = ["## Verdicts (nominal scenario, test split)", ""]
    for c in cells:
        vs = [v for v in rep.verdicts if c is None or v.get("cell") == c]
        if c is not None:
            head += [f"**Cell `{c}`**", ""]
        head += [
            f"- **{v['claim']}**: {v['verdict']} ({v['significant_for']} of {v['comparisons']} "
            f"comparisons significantly for, {v['significant_against']} against, after Holm)"
            for v in vs
        ] or ["- no verdict (no comparison ran)"]
        head += [
            "",
            f"Table I in one line (success rate, best first): {table_i_line(rep.table, c)}",
            "",
        ]
    head += [f"Full tables, every comparison and the plots: {full} (artifacts `report/`).", ""]
    text = "\n".join(head) + "\n" + description
    rest = "\n## The report\n\n" + rep.markdown
    tail = f"\n\n*(cut here to fit MLflow's description limit: the whole report is {full})*"
    if len(text) > limit:  # the verdicts alone are too long: their bullets without the tables
        text = text[: limit - len(tail)] + tail
    elif len(text) + len(rest) <= limit:
        text += rest
    else:
        cut = rest[: limit - len(text) - len(tail)]
        cut = cut[: cut.rfind("\n")] if "\n" in cut else ""  # never mid-row
        text += cut + tail
    return text


def prewarm(config: DictConfig) -> dict:
    """D, P, the MPC references and the baselines, once, in the parent, before any job.

    Returns the baselines of the test split ``{baseline: {scenario: metrics}}``.
    """
    from pimpcs.evaluation.evaluate import mpc_references
    from pimpcs.runs.pipeline import hull_points, load_data, lyapunov_profile

    spec = build_spec(config)
    f = spec.foundation
    cache = ArtifactCache(f.cache_dir)
    with f.parallel():
        r, d, key, _ = load_data(f, cache, spec.data.filter)
        fit = lyapunov_profile(spec, cache, d, key)
        # per_seed test episodes: the baselines on the configured seed's own
        cases = spec.eval.draw(f.system, f.sim, hull_points(r, f.system), spec.seed)["test"]
        _, _, base = mpc_references(
            f.system, f.sim, f.expert, spec.eval, cache, cases, f.n_jobs, fit.P
        )
    return base
