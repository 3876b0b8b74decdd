"""The config's nodes: checked against their declared schema and built into dataclasses."""

from __future__ import annotations

import difflib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import yaml
from hydra.utils import get_class
from omegaconf import DictConfig, OmegaConf

from pimpcs.util.schema import check, setting

CONF = Path(__file__).resolve().parents[2] / "conf"  # the package's Hydra config groups
SWEEPS = CONF.parent / "sweeps"  # the sweep definitions: a second config root (group sweep/)


class ConfigError(ValueError):
    """A user-facing configuration error."""


def build_node(cfg: DictConfig, key: str) -> Any:
    """The dataclass a node's ``_target_`` names, built from its settings checked against the
    declared schema (:mod:`pimpcs.util.schema`)."""
    node = OmegaConf.select(cfg, key)
    if node is None:
        raise ConfigError(f"missing config key '{key}'")
    raw = OmegaConf.to_container(node, resolve=True)
    target = raw.pop("_target_", None) if isinstance(raw, dict) else None
    if not isinstance(target, str) or not target.startswith("pimpcs."):
        raise ConfigError(f"'{key}' must name a pimpcs settings class in _target_, got {target!r}")
    cls = get_class(target)
    try:
        return cls(**check(cls, raw, key))
    except ValueError as e:
        raise ConfigError(str(e)) from None


@dataclass(frozen=True)
class Top:
    """The top-level settings of ``conf/config.yaml``."""

    # seeds are offset per member and episode: within numpy's and torch's 32-bit range
    seed: int = setting(0, ge=0, le=2**31 - 1)
    n_jobs: int = setting(2, ge=1, le=1024)
    backend: str = setting("loky", choices=("loky", "ray"))
    ray_address: str | None = "auto"
    cache_dir: str = ".cache/pimpcs"
    run_name: str | None = None


@dataclass(frozen=True)
class Cert:
    """``cert``: the statistical certificate's confidence and the bound to size a test for."""

    delta: float = setting(0.05, gt=0, lt=1)
    target: float = setting(0.95, gt=0, lt=1)


def section(cfg: DictConfig, key: str | None, cls: type, skip: tuple[str, ...] = ()) -> Any:
    """Validate a config node against a schema dataclass and build it."""
    if key is None:  # top-level keys only (never resolve the whole config, e.g. hydra.*)
        values = {f.name: cfg[f.name] for f in fields(cls) if f.name in cfg}
    else:
        node = OmegaConf.select(cfg, key)
        if node is None:
            raise ConfigError(f"missing config key '{key}'")
        values = OmegaConf.to_container(node, resolve=True)
    values = {k: v for k, v in values.items() if k not in skip}
    try:
        return cls(**check(cls, values, key or "config"))
    except ValueError as e:
        raise ConfigError(str(e)) from None


def choices(group: str) -> list[str]:
    """The names of a config group's files (``conf/<group>``, subfolders as ``a/b``)."""
    d = CONF / group
    return sorted(p.relative_to(d).with_suffix("").as_posix() for p in d.rglob("*.yaml"))


def known_top_level_keys() -> set[str]:
    """The top-level keys some pimpcs config defines: the primary configs' own keys (the main
    run's and every command's), the config groups, and Hydra's node."""
    keys = {"hydra"} | {p.name for p in CONF.iterdir() if p.is_dir()}
    for f in CONF.glob("*.yaml"):
        node = yaml.safe_load(f.read_text()) or {}
        keys |= {str(k) for k in node if k != "defaults"}
    return keys


def check_top_level_keys(cfg: DictConfig) -> None:
    """A top-level key no pimpcs config defines (``+sed=3`` for ``seed=3``) is refused, with
    the nearest known keys: Hydra's ``+`` adds any key, which pimpcs would silently ignore."""
    known = known_top_level_keys()
    unknown = sorted(k for k in cfg if k not in known)
    if unknown:
        k = unknown[0]
        near = difflib.get_close_matches(k, sorted(known), n=3)
        hint = f"; did you mean {' or '.join(near)}?" if near else ""
        raise ConfigError(
            f"{k}={OmegaConf.select(cfg, k, throw_on_resolution_failure=False)!r} is invalid: "
            f"no pimpcs "
            f"setting is called '{k}'{hint} (known top-level keys: {', '.join(sorted(known))})"
        )
