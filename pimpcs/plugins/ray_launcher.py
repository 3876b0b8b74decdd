"""Hydra launcher on a Ray cluster: ``hydra/launcher=pimpcs_ray`` (``conf/hydra/launcher``).

Why our own and not ``hydra-ray-launcher`` 1.2.2 (checked with Hydra 1.4.0rc3, docs "Many
machines"): its launcher writes ``object_store_memory`` into a struct config node, which
OmegaConf 2.4 refuses (``ConfigKeyError`` before any job starts), and it pins ``cloudpickle``
2.2.1 against joblib 1.6's ``cloudpickle>=3`` and installs the AWS autoscaler (boto3). What it
does for a local cluster is small: this module does the same on ``ray`` alone, plus what a
sweep here needs -- jobs run in the launch directory (relative cache and MLflow paths mean the
same on every worker; many machines need a shared filesystem or the same checkout path), results
come back in submission order, and a driver stopped by Ctrl-C / SIGTERM cancels its jobs (a
killed driver's tasks die with it: Ray fate-shares tasks with their owner).

Each job is one Ray task needing ``num_cpus`` CPUs; the cluster's CPUs bound how many run at
once. Ray reuses worker processes, so a worker's imports and compiled CasADi functions serve
the jobs after its first (``max_calls: 1`` in ``remote`` gives each job a fresh process).
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.core.singleton import Singleton
from hydra.core.utils import JobReturn, filter_overrides, run_job, setup_globals
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf, open_dict

log = logging.getLogger(__name__)


def _run_on_worker(
    hydra_context: HydraContext,
    sweep_config: DictConfig,
    task_function: TaskFunction,
    singleton_state: dict[Any, Any],
) -> JobReturn:
    """One Hydra job inside a Ray worker: Hydra's globals restored, then ``run_job``."""
    setup_globals()
    Singleton.set_state(singleton_state)
    HydraConfig.instance().set_config(sweep_config)
    cwd = sweep_config.hydra.runtime.cwd
    if cwd and Path(cwd).is_dir():
        os.chdir(cwd)  # the launch directory: relative paths resolve as in the driver
    return run_job(
        hydra_context=hydra_context,
        task_function=task_function,
        config=sweep_config,
        job_dir_key="hydra.sweep.dir",
        job_subdir_key="hydra.sweep.subdir",
    )


class RayLauncher(Launcher):
    """Run each job of a sweep as a Ray task on the cluster at ``address``.

    ``address``: ``auto`` (the cluster ``ray start`` made on this machine, or ``RAY_ADDRESS``),
    ``host:port`` of a head node, or null for a throw-away local cluster of this process.
    ``num_cpus``: CPUs each job reserves. ``n_jobs``: at most this many jobs in flight (null:
    as many as the cluster's CPUs take). ``remote``: more ``ray.remote`` options (``max_calls``,
    ``memory``, ``resources``, ...). ``init``: more ``ray.init`` keywords (``runtime_env``, ...).
    The joblib launcher's other keys (``JOBLIB_ONLY``), which experiment files written for it
    set, are accepted and have no effect here.
    """

    JOBLIB_ONLY = frozenset(
        {"inner_max_num_threads", "verbose", "backend", "prefer", "require", "pre_dispatch",
         "batch_size", "temp_folder", "max_nbytes", "mmap_mode", "timeout"}
    )  # fmt: skip

    def __init__(
        self,
        address: str | None = "auto",
        num_cpus: float = 1,
        n_jobs: int | None = None,
        remote: dict[str, Any] | None = None,
        init: dict[str, Any] | None = None,
        **joblib_keys: Any,
    ) -> None:
        if not float(num_cpus) > 0:
            raise ValueError(f"hydra.launcher.num_cpus={num_cpus} is invalid: need > 0")
        if n_jobs is not None and int(n_jobs) < 1:
            raise ValueError(f"hydra.launcher.n_jobs={n_jobs} is invalid: need >= 1 or null")
        unknown = sorted(set(joblib_keys) - self.JOBLIB_ONLY)
        if unknown:
            raise ValueError(
                f"hydra.launcher: unknown keys {unknown} for pimpcs_ray; valid: address, "
                f"num_cpus, n_jobs, remote, init (and joblib's {sorted(self.JOBLIB_ONLY)})"
            )
        self.n_jobs = None if n_jobs is None else int(n_jobs)
        self.address = address
        self.num_cpus = float(num_cpus)
        self.remote = _plain(remote)
        self.init = _plain(init)
        self.hydra_context: HydraContext | None = None
        self.task_function: TaskFunction | None = None
        self.config: DictConfig | None = None
        # launch() may run in several threads at once (the tuning sweeper's refill): one
        # connects, and cancel() reaches every thread's tasks
        self._lock = threading.Lock()
        self._inflight: set[Any] = set()

    def setup(
        self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig
    ) -> None:
        self.config, self.hydra_context, self.task_function = config, hydra_context, task_function

    def _connect(self) -> None:
        # joblib is imported where used: a command's config check and --help run without it; ray
        # comes from the scale extra, which may be missing (docs/development.md, Imports)
        import ray

        with self._lock:
            if ray.is_initialized():
                return
            from pimpcs.util.parallel import connect_ray

            log.info("connecting to Ray at %s", self.address or "a new local cluster")
            init = {"log_to_driver": True, **self.init}
            connect_ray(self.address, setting="hydra.launcher.address", **init)

    def cancel(self) -> None:
        """Stop the tasks of every launch() in flight (a sweeper stopping in another thread)."""
        import ray

        with self._lock:
            refs = list(self._inflight)
        for r in refs:
            with contextlib.suppress(Exception):  # finished or gone already
                ray.cancel(r, force=True)

    def launch(
        self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int
    ) -> Sequence[JobReturn]:
        import ray

        assert self.config is not None and self.hydra_context is not None
        assert self.task_function is not None
        setup_globals()
        self._connect()
        sweep_dir = Path(str(self.config.hydra.sweep.dir)).absolute()
        sweep_dir.mkdir(parents=True, exist_ok=True)
        log.info("Ray launcher: %d jobs, sweep dir %s", len(job_overrides), sweep_dir)
        task = ray.remote(num_cpus=self.num_cpus, **self.remote)(_run_on_worker)
        refs: list[Any] = []
        pending: list[Any] = []  # submitted, not finished
        try:
            for i, overrides in enumerate(job_overrides):
                while self.n_jobs is not None and len(pending) >= self.n_jobs:
                    _, pending = ray.wait(pending, num_returns=1)  # a slot frees up
                idx = initial_job_idx + i
                log.info("\t#%d : %s", idx, " ".join(filter_overrides(overrides)))
                cfg = self.hydra_context.config_loader.load_sweep_config(
                    self.config, list(overrides)
                )
                with open_dict(cfg):
                    cfg.hydra.job.id = f"ray_{idx}"
                    cfg.hydra.job.num = idx
                    cfg.hydra.sweep.dir = str(sweep_dir)  # absolute: the worker's cwd may differ
                refs.append(
                    task.remote(self.hydra_context, cfg, self.task_function, Singleton.get_state())
                )
                pending.append(refs[-1])
                with self._lock:
                    self._inflight.add(refs[-1])
            return ray.get(refs)
        except BaseException:
            # Ctrl-C, SIGTERM (SystemExit) or a lost cluster: stop what is still running
            for r in refs:
                with contextlib.suppress(Exception):  # finished or gone already
                    ray.cancel(r, force=True)
            raise
        finally:
            with self._lock:
                self._inflight.difference_update(refs)


def _plain(node: Any) -> dict[str, Any]:
    if node is None:
        return {}
    if isinstance(node, DictConfig):
        return dict(OmegaConf.to_container(node, resolve=True))  # type: ignore[arg-type]
    return dict(node)
