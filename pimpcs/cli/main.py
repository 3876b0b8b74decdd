"""Hydra entry point of ``python -m pimpcs``: one tracked run, an ensemble, a sweep's job (the
run itself: :mod:`pimpcs.runs.tracked`)."""

from __future__ import annotations

import logging
import sys

import hydra
from omegaconf import DictConfig

from pimpcs.cli import CONF, exit_on_config_error, guarded
from pimpcs.config import ConfigError, build_spec
from pimpcs.runs.tracked import (
    ensemble_members,
    is_multirun,
    run_ensemble,
    run_tracked,
    run_untracked,
)
from pimpcs.util.interrupts import Interrupted, exit_now_if_abandoned, interruptible

log = logging.getLogger("pimpcs")


@hydra.main(config_path=CONF, config_name="config")
@guarded("pimpcs")
def main(cfg: DictConfig) -> dict[str, float] | None:
    """``python -m pimpcs``: validate, then data -> P -> train -> evaluate in an MLflow run."""
    try:
        spec = build_spec(cfg)
        members = ensemble_members(cfg, spec) if spec.ensemble_seeds else None
    except ConfigError as e:
        exit_on_config_error(e)
    try:
        # SIGINT/SIGTERM end the run KILLED and stop the workers
        with interruptible(), spec.foundation.parallel():
            if members:
                metrics = run_ensemble(cfg, members)
            elif cfg.tracking.enabled:
                metrics = run_tracked(cfg, spec)
            else:
                metrics = run_untracked(spec)
    except Interrupted as e:  # also in a sweep: a signal stops it, it does not skip a job
        print(f"pimpcs: {e}", file=sys.stderr)
        if not is_multirun():
            exit_now_if_abandoned(e.exit_code)
        sys.exit(e.exit_code)
    except Exception as e:
        if is_multirun():  # a failed run is recorded as FAILED and the sweep goes on
            log.error("run failed: %s: %s", type(e).__name__, e)
            return None
        raise  # guarded(): one line, the traceback in the job's log folder, exit 1
    return {k: float(v) for k, v in metrics.items()}
