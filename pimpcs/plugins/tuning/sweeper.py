"""The Hydra sweeper: ``python -m pimpcs +sweep=tune -m``.

A thin class over the study's parts, as Hydra's own Optuna plugin separates its sweeper from its
implementation: its settings (``conf/hydra/sweeper/pimpcs_optuna.yaml``, a study's in
``sweeps/sweep/``), ``setup`` (the launcher) and ``sweep`` (open the study, recover, run, write the
front). Asking and telling trials: :mod:`~pimpcs.plugins.tuning.trials`; scheduling them:
:mod:`~pimpcs.plugins.tuning.scheduling`; crash recovery:
:mod:`~pimpcs.plugins.tuning.recovery`.
"""

from __future__ import annotations

import atexit
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hydra.core.plugins import Plugins
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf

from pimpcs.config import build_spec, ensemble_refusal
from pimpcs.plugins.tuning.recovery import terminate_if_running
from pimpcs.plugins.tuning.scheduling import Scheduling
from pimpcs.plugins.tuning.space import distributions, overridden_dimensions
from pimpcs.plugins.tuning.storage import (
    ForeignStorage,
    check_study_storage,
    default_storage,
    first_use_lock,
    sqlite_path,
)
from pimpcs.runs.sweep import prewarm
from pimpcs.tracking.run_record import command_line, set_view
from pimpcs.tracking.store import ensure_experiment, resolve_uri, sqlite_file
from pimpcs.verification.enclosure import ACTS

log = logging.getLogger(__name__)


class OptunaSweeper(Scheduling, Sweeper):
    """Ask-and-tell Hydra sweeper: one job per trial, its seeds trained as one stacked ensemble
    (``ensemble=false``, or where the settings rule an ensemble out: one job per seed), the
    mean over seeds told Optuna.

    ``heartbeat_interval`` / ``grace_period`` (seconds) are Optuna's heartbeat settings: a trial
    without a heartbeat for ``grace_period`` is failed and, up to ``max_retry`` times, retried.
    """

    def __init__(
        self,
        study_name: str,
        n_trials: int,
        search_space: dict[str, Any],
        storage: str | None = None,
        seeds: Sequence[int] = (0, 1, 2),
        n_parallel: int = 2,
        objectives: Sequence[str] = ("val/success_rate", "val/safe_rate"),
        directions: Sequence[str] = ("maximize", "maximize"),
        weighted: dict[str, float] | None = None,
        sampler_seed: int = 0,
        heartbeat_interval: int = 10,
        grace_period: int = 30,
        max_retry: int | None = 3,
        ensemble: bool = True,
        refill: bool = True,
    ) -> None:
        super().__init__()
        if n_trials < 1 or n_parallel < 1 or not seeds:
            raise ValueError("hydra.sweeper: n_trials, n_parallel >= 1 and seeds non-empty")
        if not 1 <= int(heartbeat_interval) < int(grace_period):
            raise ValueError(
                "hydra.sweeper: need 1 <= heartbeat_interval < grace_period (seconds), got "
                f"{heartbeat_interval} and {grace_period}"
            )
        self.study_name, self.n_trials, self.storage = study_name, int(n_trials), storage
        self.space = (
            OmegaConf.to_container(search_space, resolve=True)
            if isinstance(search_space, DictConfig)
            else dict(search_space)
        )
        self.dists = distributions(self.space)
        self.seeds = [int(s) for s in seeds]
        self.n_parallel = int(n_parallel)
        self.objectives, self.directions = list(objectives), list(directions)
        self.weighted = dict(weighted) if weighted else None
        self.sampler_seed = sampler_seed
        self.heartbeat_interval, self.grace_period = int(heartbeat_interval), int(grace_period)
        self.max_retry = None if max_retry is None else int(max_retry)
        # one job per trial training its seeds as one stacked ensemble (ensemble_seeds): each
        # seed's run as its own job's (tests/test_ensemble); false: one job per seed
        self.ensemble = bool(ensemble)
        # start the next trial when one ends (true), or n_parallel at a time (false)
        self.refill = bool(refill)
        if len(self.objectives) != len(self.directions):
            raise ValueError("hydra.sweeper: objectives and directions differ in length")

    def setup(
        self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig
    ) -> None:
        self.hydra_context, self.config = hydra_context, config
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config
        )

    def sweep(self, arguments: list[str]) -> Any:
        # mlflow is imported where used: a command's config check and --help run without it
        # (docs/development.md, Imports)
        import mlflow

        assert self.config is not None and self.launcher is not None
        clashes = overridden_dimensions(self.space, arguments)
        formal = self._formal_refusal(arguments)
        if clashes or formal:  # before anything is written: no study, no run
            why = [*clashes, *([formal] if formal else [])]
            print("pimpcs: configuration error: " + "\n  ".join(why), file=sys.stderr)
            sys.exit(2)
        cfg = self.config
        self.storage = self.storage or default_storage()
        try:  # another program's database is never adopted (before MLflow or Optuna open it)
            check_study_storage(self.storage)
            _not_the_tracking_store(self.storage, cfg.tracking.uri)
        except ForeignStorage as e:
            print(f"pimpcs: configuration error: {e}", file=sys.stderr)
            sys.exit(2)
        why = self._no_ensemble(arguments) if self.ensemble else None
        if why:
            log.warning("hydra.sweeper.ensemble: %s; one job per seed", why)
            self.ensemble = False
        uri = resolve_uri(cfg.tracking.uri)
        exp_id = ensure_experiment(uri, cfg.tracking.experiment)
        # the tuning view: the objectives, the best values, the search space's parameters
        objs = ("objective",) if self.weighted else tuple(self.objectives)
        set_view(uri, exp_id, "tuning", objs, tuple(self.dists))
        client = mlflow.MlflowClient(uri)
        self.command = command_line(["-m", *cfg.hydra.overrides.task])
        study = self._study()
        with first_use_lock(self.storage):  # drivers starting together make one parent run
            parent = self._mlflow_parent(client, exp_id)
        atexit.register(terminate_if_running, client, parent, "KILLED")
        self._recover(study, client, exp_id, parent)
        sweep_dir = Path(cfg.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, sweep_dir / "multirun.yaml")
        prewarm(cfg)  # D, P and MPC references once, before parallel jobs
        log.info(
            "study %s in %s: %d of %d trials done; MLflow parent run %s",
            self.study_name,
            self.storage,
            self._counted(study),
            self.n_trials,
            parent,
        )
        # past every job number a trial so far can have used (one job per trial or per seed),
        # so that a study resumed with the other hydra.sweeper.ensemble writes no job's folder
        job_idx = len(study.trials) * len(self.seeds)
        with self.beat:
            if self.refill:
                self._sweep_refilling(study, client, exp_id, parent, arguments, job_idx)
            else:
                self._sweep_batches(study, client, exp_id, parent, arguments, job_idx)
        self._finish(study, client, parent, sweep_dir)
        return None

    def _no_ensemble(self, arguments: list[str]) -> str | None:
        """Why a trial's seeds cannot be one stacked ensemble (data that depends on the seed,
        early stopping: :func:`~pimpcs.config.ensemble_refusal`), or None."""
        keys = ("train.val_fraction", "train.patience", "train.lr_schedule")
        dims = [str(d.get("key", "")) for d in self.space.values()]
        varied = [k for k in dims if k in keys or k.startswith("data.")]
        if varied:
            return f"the search space varies {varied}"
        try:
            loader = self.hydra_context.config_loader
            return ensemble_refusal(build_spec(loader.load_sweep_config(self.config, arguments)))
        except Exception:  # a bad config: each job reports it
            return None

    def _formal_refusal(self, arguments: list[str]) -> str | None:
        """Why the study's proof stage could not give its results, or None: ``verify/*``
        objectives with the stage off (it is part of a tracked run: ``verify.enabled`` and
        ``tracking.enabled``), or the stage on with activations in the search space that it
        does not enclose (those trials would fail). An objective that no job returns
        otherwise stops the study at its first trial
        (:class:`~pimpcs.plugins.tuning.trials.ObjectiveNotReturned`)."""
        formal = [k for k in self.objectives if k.startswith("verify/")]
        try:
            cfg = self.hydra_context.config_loader.load_sweep_config(self.config, arguments)
        except Exception:  # a bad config: each job reports it
            return None
        off = [k for k in ("verify.enabled", "tracking.enabled")
               if not OmegaConf.select(cfg, k, default=False)]  # fmt: skip
        if formal and off:
            return (
                f"hydra.sweeper.objectives=[{','.join(self.objectives)}] is invalid: "
                f"{', '.join(formal)} {'is' if len(formal) == 1 else 'are'} logged only by "
                f"the proof stage of a tracked run, and the jobs would run with "
                f"{', '.join(k + '=false' for k in off)}: add " + " ".join(k + "=true" for k in off)
            )
        for name, d in self.space.items() if "verify.enabled" not in off else ():
            choices = list(d.get("choices", ())) if d.get("key") == "model.activation" else []
            if bad := [c for c in choices if c not in ACTS]:
                return (
                    f"hydra.sweeper.search_space.{name}.choices=[{','.join(choices)}] is "
                    f"invalid with verify.enabled=true: the proof stage encloses "
                    f"{', '.join(ACTS)}, not "
                    f"{', '.join(bad)}; e.g. hydra.sweeper.search_space.{name}.choices="
                    f"[{','.join(c for c in choices if c in ACTS)}]"
                )
        return None


def _not_the_tracking_store(storage: str, tracking_uri: str | None) -> None:
    """The study's storage and MLflow's store are two files: one program's tables each."""
    db, mlflow_db = sqlite_path(storage), sqlite_file(resolve_uri(tracking_uri))
    if db is not None and mlflow_db is not None and db.resolve() == mlflow_db.resolve():
        raise ForeignStorage(
            f"hydra.sweeper.storage={storage!r} is invalid: it is the MLflow store of "
            f"tracking.uri={tracking_uri!r}; give the study its own file (e.g. optuna.db)"
        )
