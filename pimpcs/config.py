"""Config at the edge: validate the composed Hydra config and build the core dataclasses.

Every check names the key, the bad value and the valid choices, so a bad config fails at start,
before any run is opened or any cache entry is written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra.utils import instantiate, to_absolute_path
from omegaconf import DictConfig, OmegaConf

TERMS = ("L1", "L2", "L3", "L3~", "L4", "L4~")


class ConfigError(ValueError):
    """A user-facing configuration error."""


def _build(cfg: DictConfig, key: str) -> Any:
    node = OmegaConf.select(cfg, key)
    if node is None:
        raise ConfigError(f"missing config key '{key}'")
    try:
        return instantiate(node, _convert_="all", _execution_whitelist_="pimpcs.*")
    except Exception as e:  # instantiate wraps the dataclass's own ValueError
        cause = e.__cause__ or e
        raise ConfigError(f"invalid '{key}': {cause}") from None


def _check_positive(cfg: DictConfig, key: str, integer: bool = False) -> None:
    v = OmegaConf.select(cfg, key)
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
    if integer:
        ok = ok and float(v).is_integer()
    if not ok:
        kind = "a positive integer" if integer else "a positive number"
        raise ConfigError(f"{key}={v!r} is invalid: it must be {kind}")


@dataclass
class Built:
    """The core objects the pipeline needs, built from a validated config."""

    dynamics: Any
    expert: Any
    dataset: Any
    sim: Any
    cache_dir: Path
    n_jobs: int


def build_foundation(cfg: DictConfig) -> Built:
    """Validate and build dynamics, expert, dataset, simulation and cache settings."""
    _check_positive(cfg, "dynamics.dt_c")
    _check_positive(cfg, "n_jobs", integer=True)
    return Built(
        dynamics=_build(cfg, "dynamics"),
        expert=_build(cfg, "expert"),
        dataset=_build(cfg, "dataset"),
        sim=_build(cfg, "sim"),
        cache_dir=Path(to_absolute_path(str(cfg.cache_dir))),
        n_jobs=int(cfg.n_jobs),
    )
