"""Checks of Hydra's own settings before Hydra acts on them (a callback of every command's
config, ``conf/config.yaml``): the run's or sweep's output folder can be made (Hydra would
otherwise die with a traceback while creating it) and the launcher's ``n_jobs`` is a job count
(joblib would fail after the sweep started). A bad value is one line naming the key and exit 2.
"""

from __future__ import annotations

import sys
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from pimpcs.config import ConfigError, check_writes, store_sources, writable_dir
from pimpcs.util.outputs import Output


def _refuse(message: str) -> None:
    print(f"pimpcs: configuration error: {message}", file=sys.stderr)
    sys.exit(2)


def _folder(config: DictConfig, key: str) -> None:
    """``key``'s folder can be made, and it is not inside a store the run uses (the cache,
    the MLflow store's files and artifacts): Hydra writes its ``.hydra/`` and log there."""
    try:
        value = OmegaConf.select(config, key)
    except Exception as e:  # an interpolation that does not resolve
        _refuse(f"{key}: {str(e).splitlines()[0]}")
        return
    if value is None:
        return
    try:
        path = writable_dir(key, str(value))
        uri = OmegaConf.select(config, "tracking.uri", default=None)
        job = OmegaConf.select(config, "hydra.job.name", default=None) or "main"
        check_writes(
            [Output(key, str(value), path, "dir", (".hydra", f"{job}.log", "multirun.yaml"))],
            store_sources(
                OmegaConf.select(config, "cache_dir", default=None),
                None if uri is None else str(uri),
                "tracking.uri",
            ),
        )
    except ConfigError as e:
        _refuse(str(e))
    except Exception as e:  # an interpolation among the stores' keys: the config checks say
        _refuse(f"{key}: {str(e).splitlines()[0]}")


class StartChecks(Callback):
    """``hydra.run.dir`` / ``hydra.sweep.dir`` creatable, ``hydra.launcher.n_jobs`` >= 1."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        _folder(config, "hydra.run.dir")

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        _folder(config, "hydra.sweep.dir")
        n_jobs = OmegaConf.select(config, "hydra.launcher.n_jobs")
        if n_jobs is not None and (
            not isinstance(n_jobs, int) or isinstance(n_jobs, bool) or n_jobs == 0 or n_jobs < -1
        ):
            _refuse(
                f"hydra.launcher.n_jobs={n_jobs!r} is invalid: the number of parallel jobs, an "
                "integer >= 1 (or -1: one per core)"
            )
