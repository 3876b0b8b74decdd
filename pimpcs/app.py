"""Hydra entry points: ``python -m pimpcs`` (one tracked run) and ``python -m pimpcs.data``."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from pimpcs.config import ConfigError, build_foundation

log = logging.getLogger("pimpcs")
CONF = str(Path(__file__).resolve().parent.parent / "conf")


def _fail(e: Exception) -> None:
    print(f"pimpcs: configuration error: {e}", file=sys.stderr)
    sys.exit(2)


@hydra.main(config_path=CONF, config_name="export")
def data_main(cfg: DictConfig) -> None:
    from pimpcs.cache import ArtifactCache
    from pimpcs.data import Dataset, expert_rollouts, export

    try:
        b = build_foundation(cfg)
    except ConfigError as e:
        _fail(e)
    s0 = b.dataset.states()
    rollouts, entry, hit = expert_rollouts(
        ArtifactCache(b.cache_dir),
        b.dynamics,
        b.expert,
        b.sim,
        s0,
        n_jobs=b.n_jobs,
        desc="dataset D",
    )
    d = Dataset.from_rollouts(rollouts)
    npz, sysjson = export(d, b.dynamics, hydra.utils.to_absolute_path(cfg.export_dir))
    flagged = rollouts.failed_trajectories
    log.info(
        "D: %d trajectories, %d tuples (%s cache %s); %d trajectories with failed solves%s",
        len(s0),
        len(d),
        "from" if hit else "new",
        entry,
        len(flagged),
        f" {flagged.tolist()}" if len(flagged) else "",
    )
    log.info("wrote %s and %s", npz, sysjson)
