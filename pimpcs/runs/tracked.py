"""The tracked run: one run of the pipeline inside an MLflow run, an ensemble job's member runs,
and the untracked form (``tracking.enabled=false``).

The command that calls them is :mod:`pimpcs.cli.main` (``python -m pimpcs``)."""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from hydra.utils import get_original_cwd
from omegaconf import DictConfig, OmegaConf, open_dict

from pimpcs.analysis.table_i import controller_label, controller_number, term_label
from pimpcs.config import build_spec
from pimpcs.deploy.export import export_all
from pimpcs.learn.diagnostics import plot_shares
from pimpcs.learn.model import n_parameters
from pimpcs.runs.proof import run_stage
from pimpcs.simulation.metrics import HEADLINE
from pimpcs.tracking.races import retry_insert_race
from pimpcs.tracking.run_record import (
    CONTROLLER_RUN,
    ROW_KIND,
    by_split,
    defined,
    run_description,
    split_settings,
)
from pimpcs.tracking.store import flatten, resolve_uri, tracked_run
from pimpcs.util.cache import ArtifactCache

log = logging.getLogger("pimpcs")


def _log_metrics(metrics: dict[str, float]) -> None:
    log.info("metrics: %s", ", ".join(f"{k}={metrics[k]:.4g}" for k in HEADLINE if k in metrics))


def is_multirun() -> bool:
    try:
        return HydraConfig.get().mode.name == "MULTIRUN"
    except ValueError:
        return False


def _sweep_parent() -> dict[str, str] | None:
    """The sweep's parent MLflow run, written by
    :class:`pimpcs.runs.sweep.MLflowSweepCallback`."""
    try:
        f = Path(HydraConfig.get().sweep.dir) / "mlflow_parent.json"
    except ValueError:
        return None
    return json.loads(f.read_text()) if is_multirun() and f.exists() else None


def ensemble_members(cfg: DictConfig, spec) -> list[tuple[DictConfig, Any]]:
    """The runs of an ensemble job: ``ensemble_controllers`` (each composed as
    ``controller=<name>`` with the job's other overrides) x ``ensemble_seeds``, as
    (config, spec) pairs. Raises ConfigError before anything is written."""

    def plain(c: DictConfig) -> DictConfig:  # without the hydra node: not resolvable here
        return OmegaConf.create(OmegaConf.to_container(c))

    if not spec.ensemble_controllers:
        pairs = [(plain(cfg), spec)]
    else:
        ov = HydraConfig.get().overrides
        task = [o for o in ov.task if o.split("=")[0] != "controller"]
        # the command line's search path (a system's or experiment's conf folder of one's own)
        task = [o for o in ov.hydra if o.split("=")[0].lstrip("+") == "hydra.searchpath"] + task
        pairs = []
        for c in spec.ensemble_controllers:
            cc = compose(config_name="config", overrides=[*task, f"controller={c}"])
            pairs.append((plain(cc), build_spec(cc)))
    out = []
    for c, sp in pairs:
        for seed in spec.ensemble_seeds:
            m = c.copy()
            with open_dict(m):
                m.seed = seed
                if cfg.run_name:
                    ls = f"-{sp.loss_set.name}" if spec.ensemble_controllers else ""
                    m.run_name = f"{cfg.run_name}{ls}-seed{seed}"
            out.append((m, replace(sp, seed=seed)))
    return out


def run_ensemble(cfg: DictConfig, members: list[tuple[DictConfig, Any]]) -> dict[str, float]:
    """An ensemble job: D and P once, the member runs trained as one stacked ensemble, then
    each evaluated and logged as its own MLflow run. Returns ``seed<s>/<metric>`` for each
    (``<controller>/seed<s>/<metric>`` with ``ensemble_controllers``).

    Where a member diverges, the runs are trained one by one instead, each in its own run as
    its own job would be: the diverging ones end FAILED, the others FINISHED; then the job
    raises the first failure."""
    # casadi, cvxpy, joblib and mlflow are imported where used: a command's config check and --help
    # run without them (docs/development.md, Imports)
    from pimpcs.learn.train import TrainingDiverged
    from pimpcs.runs import pipeline

    specs = [sp for _, sp in members]
    cache = ArtifactCache(specs[0].foundation.cache_dir)
    prep = pipeline.prepare(specs[0], cache)
    try:
        together: list[Any] = pipeline.train_together(specs, prep)
    except TrainingDiverged as e:
        log.warning("ensemble: %s; its %d runs trained one by one", e, len(specs))
        together = [None] * len(specs)
    out: dict[str, float] = {}
    names = bool(specs[0].ensemble_controllers)
    failed: Exception | None = None
    for (c, sp), trained in zip(members, together):
        try:
            if cfg.tracking.enabled:
                m = run_tracked(c, sp, prep, trained)
            else:
                m = run_untracked(sp, prep, trained)
        except TrainingDiverged as e:  # trained alone: this run failed, the others go on
            log.error("run failed: %s: %s", type(e).__name__, e)
            failed = failed or e
            continue
        no = controller_number(sp.loss_set.terms, sp.aux.enabled)
        prefix = f"{controller_label(no) if no else sp.loss_set.name}/" if names else ""
        out |= {f"{prefix}seed{sp.seed}/{k}": float(v) for k, v in m.items()}
    if failed is not None:
        raise failed
    return out


def run_tracked(cfg: DictConfig, spec, prepared=None, trained=None) -> dict[str, float]:
    """Run the pipeline inside an MLflow run and log everything the UI needs (``prepared`` /
    ``trained``: an ensemble's shared stages and this run's member)."""

    import mlflow

    from pimpcs.runs import pipeline

    try:
        base = get_original_cwd()
    except ValueError:
        base = None
    uri = resolve_uri(cfg.tracking.uri, base)
    # MLflow's download bars while it checks the input example against the signature: noise
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    parent = _parent(cfg)
    no = controller_number(spec.loss_set.terms, spec.aux.enabled)
    tags = _run_tags(cfg, spec, no, parent)
    # one name everywhere: the tag (a control such as no1t / no1w names itself in its config)
    label = tags["controller"]
    name = cfg.run_name or f"{label}-{spec.loss_set.name}-{spec.aux.kind}-seed{spec.seed}"
    cache = ArtifactCache(spec.foundation.cache_dir)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    params, launch = split_settings(flatten(resolved))  # launch settings: tags, not parameters
    params["controller"] = label  # the factor an ablation varies, named as the tag
    if "loss_set.terms" in params:  # the terms as the metrics name them (L3_aux, read as L3~)
        params["loss_set.terms"] = str([term_label(t) for t in spec.loss_set.terms])
    with tracked_run(
        uri, cfg.tracking.experiment, name, {**tags, **launch}, parent["run_id"] if parent else None
    ) as run:
        log.info(
            "MLflow run %s in %s (experiment %s)", run.info.run_id, uri, cfg.tracking.experiment
        )
        mlflow.log_params(params)
        mlflow.log_dict(resolved, "config.yaml")
        loggers = _TrainingLog(uri, run.info.run_id)
        stages, res, ev, summary = pipeline.run(
            spec,
            cache,
            on_epoch=loggers.on_epoch,
            on_round=loggers.on_round,
            prepared=prepared,
            trained=trained,
            on_history=loggers.on_history,
        )
        log.info("logging metrics and artifacts to run %s", run.info.run_id)
        metrics = {**ev.metrics, **summary, "model/n_parameters": n_parameters(res.model)}
        _log_outputs(
            cfg,
            spec,
            no,
            label,
            name,
            uri,
            run.info.run_id,
            loggers.last_epoch,
            stages,
            res,
            ev,
            metrics,
        )
        _log_metrics(metrics)
    return metrics


def _parent(cfg: DictConfig) -> dict[str, str] | None:
    """The run's parent: the sweep's (``pimpcs.runs.sweep``) or ``tracking.parent_run_id``
    (e.g. an Optuna trial's run)."""
    parent = _sweep_parent()
    if cfg.tracking.get("parent_run_id"):  # e.g. an Optuna trial's run
        parent = {
            "run_id": cfg.tracking.parent_run_id,
            "sweep_id": parent["sweep_id"]
            if parent
            else str(cfg.tracking.get("tags", {}).get("optuna_study", "tune")),
        }
    return parent


def _run_tags(cfg: DictConfig, spec, no: int | None, parent: dict[str, str] | None) -> dict:
    """The run's tags: what the report groups and filters by."""
    tags = {
        "controller": controller_label(no) if no else "custom",  # as controller=no7
        "loss_set": spec.loss_set.name,
        "loss_forms": spec.loss_set.forms.label,  # paper, or the acting forms' names
        "l2_scaling": spec.train.l2_scaling,  # L2's units: paper = physical
        # the scenarios its data were drawn under (pimpcs.analysis.distribution: the report
        # marks each test scenario in-distribution, same family or held-out)
        "trained_on": ",".join(spec.data.scenarios if spec.data.robust else ("nominal",)),
        # the data-efficiency study: which subset of D
        **(
            {"subset_seed": str(spec.data.subset_seed_of(spec.seed))}
            if spec.data.trajectories is not None
            else {}
        ),
        "aux": spec.aux.kind,
        "seed": str(spec.seed),
        "system": spec.foundation.system.name,  # the plant: runs of systems side by side
        ROW_KIND: CONTROLLER_RUN,  # not an aggregate (pimpcs.analysis.aggregates)
        **{str(k): str(v) for k, v in (cfg.tracking.get("tags") or {}).items()},
    }
    if parent:
        tags["sweep_id"] = parent["sweep_id"]
    return tags


class _TrainingLog:
    """The training's records into the MLflow run: per epoch (a run alone), an ensemble
    member's history at once, DAgger's rounds; ``last_epoch``: the step the model is logged
    at, so its page shows the final losses."""

    def __init__(self, uri: str, run_id: str) -> None:
        self.uri, self.run_id, self.last_epoch = uri, run_id, 0

    @staticmethod
    def _metrics(terms: dict[str, float]) -> dict[str, float]:
        return defined({f"train/{term_label(k)}": v for k, v in terms.items()})

    def on_epoch(self, epoch: int, terms: dict[str, float]) -> None:
        import mlflow

        self.last_epoch = max(self.last_epoch, epoch)
        mlflow.log_metrics(self._metrics(terms), step=epoch)

    def on_history(self, history: list[dict[str, float]]) -> None:
        """An ensemble member's epochs in batches of MLflow's 1,000-metric limit (one
        write per epoch cost ~7 ms each on SQLite: 1.4 s per 200-epoch run)."""
        import mlflow
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        self.last_epoch = max(self.last_epoch, len(history) - 1)
        records = [
            Metric(k, float(v), now, epoch)
            for epoch, terms in enumerate(history)
            for k, v in self._metrics(terms).items()
        ]
        client = mlflow.MlflowClient(self.uri)
        for i in range(0, len(records), 1000):
            client.log_batch(self.run_id, metrics=records[i : i + 1000], synchronous=True)

    @staticmethod
    def on_round(r: int, rec: dict[str, float]) -> None:
        """Dataset growth and expert cost per aggregation round (0: perturbed rollouts)."""
        import mlflow

        mlflow.log_metrics({f"dagger/{k}": v for k, v in rec.items()}, step=r)


def _log_outputs(
    cfg: DictConfig,
    spec,
    no: int | None,
    label: str,
    name: str,
    uri: str,
    run_id: str,
    last_epoch: int,
    stages: Any,
    res: Any,
    ev: Any,
    metrics: dict[str, float],
) -> None:
    """The run's outputs into its MLflow run: the controller in every deployable form, the
    logged model, the metrics linked to it and their data, P, diagnostics, the benchmark, the
    outcomes and the plots."""
    import mlflow

    from pimpcs.tracking.mlflow_model import (
        episodes_dataset,
        log_controller_model,
        log_dataset,
    )

    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        ctrl = t / "controller"
        ctrl.mkdir()
        # TorchScript, ONNX, dependency-free C, system.json; with safety=filter the
        # filter's check as C beside controller.c (filter_check.c / .h) and its fallback,
        # the expert's MPC as C (mpc_expert.c, mpc_fallback.c / .h)
        export_all(
            res.model,
            ctrl,
            spec.foundation.learner_system,  # the model's input: its system.json
            P=stages.fit.P,
            safety=spec.safety,
            mpc=spec.foundation.expert,
        )
        mlflow.log_artifacts(str(ctrl), "controller")
        # the proof stage (verify.enabled): its metrics join the run's, linked to the model
        proof, proof_dir = run_stage(spec, ctrl, stages.fit.P, stages.dataset.s, ev.visited, t)
        metrics.update(proof)
        if proof_dir is not None:
            mlflow.log_artifacts(str(proof_dir), "verify")
        ex = stages.dataset.s[:5]
        with torch.inference_mode():
            u_ex = res.model(torch.as_tensor(ex, dtype=torch.float32)).numpy()
        f = spec.foundation
        key = stages.data_key
        src = f.cache_dir / "rollouts" / key.split("-")[0]
        ds = log_dataset(stages.dataset.s, stages.dataset.u_c, key, f.learner_system.name, src)
        # The model, the run's output, at the last epoch's step, so MLflow links the final
        # losses to it (not step 0's), before the evaluation metrics, which are linked to it
        # by id. Named after the controller and seed, registered if asked.
        model_id = log_controller_model(
            ctrl,
            ex,
            u_ex,
            name=f"{label if no else spec.loss_set.name}-seed{spec.seed}",
            step=last_epoch,
            registered_model_name=cfg.tracking.get("register_model"),
        )
        # each metric linked to the model and to the data it was computed on (the model
        # page's "Datasets used": D for the training's, the episodes for the evaluation's);
        # NaN (undefined) is not logged
        split_sets = {k: episodes_dataset(v, k, spec.eval) for k, v in ev.starts.items()}
        split_sets["train"] = ds
        for split, ms in by_split(defined(metrics)).items():
            retry_insert_race(
                mlflow.log_metrics, ms, model_id=model_id, dataset=split_sets.get(split)
            )
        mlflow.set_tag(
            "mlflow.note.content",
            run_description(name, _run_summary(spec, no), _overrides(spec), metrics),
        )
        _log_files(spec, name, uri, run_id, stages, res, ev, t)


def _log_files(
    spec, name: str, uri: str, run_id: str, stages: Any, res: Any, ev: Any, t: Path
) -> None:
    """P, the per-term diagnostics, the benchmark, the outcomes and the plots, written in ``t``
    and logged as the run's artifacts."""
    import mlflow

    from pimpcs.evaluation.benchmark import markdown, to_json
    from pimpcs.evaluation.evaluate import plot_case

    np.save(t / "P.npy", stages.fit.P)
    (t / "P.json").write_text(json.dumps(stages.fit.P.tolist()))
    mlflow.log_artifact(str(t / "P.npy"))
    mlflow.log_artifact(str(t / "P.json"))
    if res.diagnostics:  # what each loss term did (pimpcs.learn.diagnostics)
        _log_diagnostics(run_id, uri, res.diagnostics, t, name, spec.eval.plots)
    (t / "benchmark.json").write_text(to_json(ev.benchmark))
    (t / "benchmark.md").write_text(markdown(ev.benchmark) + "\n")
    mlflow.log_artifact(str(t / "benchmark.json"))
    mlflow.log_artifact(str(t / "benchmark.md"))
    mlflow.log_dict(ev.outcomes, "outcomes.json")  # paired tests (pimpcs.analysis.paired)
    if spec.eval.plots:
        for i, (sur, ref) in enumerate(ev.cases):
            mlflow.log_artifact(
                str(plot_case(sur, ref, i, t / f"case{i + 1}.png", spec.foundation.system)),
                "plots",
            )


def _run_summary(spec, no: int | None) -> str:
    """One line: which controller, on which plant, how it was trained."""
    row = f"Table I row {controller_label(no)}" if no else "a custom loss set"
    terms = " + ".join(map(term_label, spec.loss_set.terms))
    return (
        f"{row} ({terms}, loss forms {spec.loss_set.forms.label}, auxiliary set "
        f"{spec.aux.kind}) on {spec.foundation.system.name}, seed {spec.seed}"
    )


def _overrides(spec) -> list[str]:
    """The command-line overrides that reproduce this run (an ensemble member's: its own
    controller and seed in place of the ensemble's lists)."""
    try:
        task = list(HydraConfig.get().overrides.task)
    except ValueError:
        return [f"seed={spec.seed}"]
    keys = ("seed", "ensemble_seeds", "ensemble_controllers", "run_name")
    out = [o for o in task if o.split("=")[0].lstrip("+~") not in keys]
    if any(o.startswith("ensemble_controllers=") for o in task):
        no = controller_number(spec.loss_set.terms, spec.aux.enabled)
        out = [o for o in out if not o.startswith("controller=")] + [
            f"controller={controller_label(no)}"
        ]
    return [*out, f"seed={spec.seed}"]


def _log_diagnostics(
    run_id: str, uri: str, diag: list[dict], tmp: Path, title: str, plot: bool
) -> None:
    """``diag/<term>/<stat>`` metrics at each diagnosed epoch, the last ones also without a
    step, ``diagnostics.json`` and, with ``plot`` (``eval.plots``), the plot
    ``diagnostics.png`` (gradient shares over epochs)."""
    import mlflow
    from mlflow.entities import Metric

    now = int(time.time() * 1000)

    def key(k: str) -> str:
        return "diag/" + term_label(k)

    ms = [
        Metric(key(k), float(v), now, int(d["epoch"]))
        for d in diag
        for k, v in d.items()
        if k != "epoch"
    ]
    client = mlflow.MlflowClient(uri)
    for i in range(0, len(ms), 1000):
        client.log_batch(run_id, metrics=ms[i : i + 1000], synchronous=True)
    (tmp / "diagnostics.json").write_text(json.dumps(diag, indent=1))
    mlflow.log_artifact(str(tmp / "diagnostics.json"))
    if plot:
        mlflow.log_artifact(str(plot_shares(diag, tmp / "diagnostics.png", f"{title}: loss terms")))


def run_untracked(spec, prepared=None, trained=None) -> dict[str, float]:
    """``tracking.enabled=false``: the same pipeline, metrics to the log only."""
    from pimpcs.runs import pipeline

    cache = ArtifactCache(spec.foundation.cache_dir)
    _, _, ev, summary = pipeline.run(spec, cache, prepared=prepared, trained=trained)
    metrics = {**ev.metrics, **summary}
    _log_metrics(metrics)
    return metrics
