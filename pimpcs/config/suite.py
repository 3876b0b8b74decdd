"""The evaluation's scenarios and splits, the data's growth and the safety filter, built
against the run's system (built once, by :func:`pimpcs.config.build_foundation`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import DictConfig, OmegaConf

from pimpcs.config.nodes import (
    CONF,
    Cert,
    ConfigError,
    build_node,
    choices,
    section,
)
from pimpcs.util.schema import check


def build_safety(cfg: DictConfig) -> Any:
    """``safety=none|filter`` (conf/safety)."""
    # casadi, cvxpy, joblib, scipy and torch are imported where used: a command's config check and
    # --help run without them (docs/development.md, Imports)
    from pimpcs.evaluation.safety import SafetySettings

    if OmegaConf.select(cfg, "safety") is None:
        return SafetySettings()
    st = build_node(cfg, "safety")
    if not isinstance(st, SafetySettings):
        raise ConfigError(f"safety must be a safety config; valid: {choices('safety')}")
    return st


def build_data(cfg: DictConfig, system: Any) -> tuple[Any, tuple[Any, ...]]:
    """``data``: how D is grown, and the scenarios (``conf/scenario``) it draws training-time
    perturbations from: a scenario of the selected suite, or any file of that group."""
    from pimpcs.learn.aggregate import DataSettings
    from pimpcs.simulation.scenarios import Scenario

    if OmegaConf.select(cfg, "data") is None:
        return DataSettings(), (Scenario(),)
    ds = build_node(cfg, "data")
    if not isinstance(ds, DataSettings):
        raise ConfigError(f"data must be a data settings config; valid: {choices('data')}")
    try:
        ds = ds.for_system(system)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    suite = OmegaConf.select(cfg, "scenario") or {}
    dup = sorted({n for n in ds.scenarios if list(ds.scenarios).count(n) > 1})
    if dup:
        raise ConfigError(
            f"data.scenarios={list(ds.scenarios)} is invalid: {dup} named more than once; "
            f"list each scenario at most once"
        )
    files = set(choices("scenario"))  # <system>/wind, generic/lag, ...
    own = system.name  # this system's suite: conf/scenario/<system.name>/<name>.yaml
    out = []
    for name in ds.scenarios:
        found = next((c for c in (f"{own}/{name}", name) if c in files), None)
        if name in suite:
            node = OmegaConf.to_container(suite[name], resolve=True)
        elif found is not None:
            node = OmegaConf.load(CONF / "scenario" / f"{found}.yaml")
            node = OmegaConf.to_container(node, resolve=True)
            name = Path(name).name  # generic/lag -> lag, the scenario's own name
        else:
            raise ConfigError(
                f"data.scenarios names {name!r}, which is not a scenario; valid: the selected "
                f"suite {sorted(suite)}, {own}'s files "
                f"{sorted(c.split('/', 1)[1] for c in files if c.startswith(own + '/'))} "
                f"or any of conf/scenario: {sorted(files)}"
            )
        node = dict(node or {})
        node.setdefault("name", name)
        try:
            out.append(Scenario(**node).check(system))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"data.scenarios: scenario {name!r}: {e}") from None
    return ds, tuple(out)


def _task_overrides(cfg: DictConfig) -> list[str]:
    """The command line's overrides: from Hydra's runtime, else a composed config's node."""
    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:
        node = OmegaConf.select(cfg, "hydra.overrides.task")
        return list(node) if node is not None else []


def _no_duplicate_choices(cfg: DictConfig, group: str) -> None:
    """``group=[a,a]``: Hydra merges the two into one config entry; refuse it, naming the key."""
    try:
        parsed = OverridesParser.create().parse_overrides(_task_overrides(cfg))
    except Exception:  # Hydra accepted them already; nothing more to say here
        return
    for o in parsed:
        if o.key_or_group.lstrip("+~") != group or not isinstance(o.value(), list):
            continue
        names = [str(v) for v in o.value()]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(
                f"{group}={o.input_line.split('=', 1)[1]} is invalid: {dup} selected more than "
                f"once (each {group} is one config entry); list each at most once"
            )


def build_scenarios(cfg: DictConfig, system: Any) -> tuple[Any, ...]:
    """The selected scenarios (``scenario=[<system>/nominal,<system>/wind]``: files
    of ``conf/scenario``), in the order selected."""
    from pimpcs.simulation.scenarios import Scenario

    node = OmegaConf.select(cfg, "scenario")
    if not node:
        raise ConfigError(
            f"scenario is empty: select at least one of {choices('scenario')}, "
            f"e.g. scenario=[{system.name}/nominal]"
        )
    _no_duplicate_choices(cfg, "scenario")
    out = []
    for name, sc in node.items():
        d = OmegaConf.to_container(sc, resolve=True)
        if not isinstance(d, dict):
            raise ConfigError(f"scenario.{name} must be a mapping of settings, got {d!r}")
        d.setdefault("name", name)
        if d["name"] != name:
            raise ConfigError(f"scenario.{name}.name={d['name']!r} must equal its key {name!r}")
        try:
            out.append(Scenario(**d).check(system))
        except TypeError as e:
            raise ConfigError(f"invalid 'scenario.{name}': {e}") from None
        except ValueError as e:
            raise ConfigError(str(e)) from None
    return tuple(out)


def build_eval(cfg: DictConfig, system: Any) -> Any:
    """Evaluation settings: scenarios, the val/test splits, test cases, timing and plots."""
    from pimpcs.evaluation.evaluate import EvalSettings
    from pimpcs.simulation.scenarios import SplitSettings

    ev = OmegaConf.select(cfg, "eval")
    if ev is None:
        raise ConfigError("missing config key 'eval'")
    scenarios = build_scenarios(cfg, system)
    raw = OmegaConf.to_container(ev, resolve=True)
    try:
        splits = {}
        for split in ("val", "test"):
            node = raw.pop(split, None)
            if not isinstance(node, dict):
                raise ConfigError(f"eval.{split} must be {{n: <int>, seed: <int>}}, got {node!r}")
            key = f"eval.{split}"
            splits[split] = SplitSettings(**check(SplitSettings, node, key), key=key)
        cert = section(cfg, "cert", Cert) if OmegaConf.select(cfg, "cert") else Cert()
        return EvalSettings(
            scenarios=scenarios, **splits, **raw, delta=cert.delta, cert_target=cert.target
        ).for_system(system)
    except TypeError as e:
        raise ConfigError(f"invalid 'eval': {e}") from None
    except ValueError as e:
        raise ConfigError(str(e)) from None
