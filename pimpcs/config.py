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


@dataclass
class RunSpec:
    """Everything one tracked run needs, validated."""

    foundation: Built
    lyapunov: Any
    loss_set: Any
    aux: Any
    model: Any
    train: Any
    eval: Any
    seed: int


def _choices(group: str) -> list[str]:
    d = Path(__file__).resolve().parent.parent / "conf" / group
    return sorted(p.stem for p in d.glob("*.yaml"))


def build_spec(cfg: DictConfig) -> RunSpec:
    """Validate the whole config and build the run's dataclasses (no side effects)."""
    from pimpcs.auxiliary import AuxSettings
    from pimpcs.losses import LossSet

    foundation = build_foundation(cfg)
    seed = OmegaConf.select(cfg, "seed")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"seed={seed!r} is invalid: it must be a non-negative integer")
    w = OmegaConf.select(cfg, "weights")
    if w is None or set(w.keys()) != {"l1", "l2", "l3", "l4"}:
        raise ConfigError(f"weights must have exactly the keys l1, l2, l3, l4, got {w}")
    for k, v in w.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not v >= 0 or v == math.inf:
            raise ConfigError(f"weights.{k}={v!r} is invalid: a weight must be finite and >= 0")
    ls_node = OmegaConf.select(cfg, "loss_set")
    if ls_node is None or "terms" not in ls_node:
        raise ConfigError(f"loss_set must name its terms; valid loss sets: {_choices('loss_set')}")
    try:
        loss_set = LossSet(
            name=str(ls_node.get("name", "custom")),
            terms=tuple(ls_node.terms),
            w1=float(w.l1),
            w2=float(w.l2),
            w3=float(w.l3),
            w4=float(w.l4),
        )
    except ValueError as e:
        raise ConfigError(str(e)) from None
    aux = _build(cfg, "aux")
    if not isinstance(aux, AuxSettings):
        raise ConfigError(f"aux must be an auxiliary sampler config; valid: {_choices('aux')}")
    if loss_set.uses_aux and not aux.enabled:
        raise ConfigError(
            f"loss_set={loss_set.name} uses {[t for t in loss_set.terms if t.endswith('~')]} "
            f"which need auxiliary states, but aux=none; pick aux from "
            f"{[c for c in _choices('aux') if c != 'none']} or a loss set without '~' terms"
        )
    _check_positive(cfg, "train.epochs", integer=True)
    _check_positive(cfg, "train.batch_size", integer=True)
    _check_positive(cfg, "train.lr")
    es = build_eval(cfg)
    return RunSpec(
        foundation=foundation,
        lyapunov=_build(cfg, "lyapunov"),
        loss_set=loss_set,
        aux=aux,
        model=_build(cfg, "model"),
        train=_build(cfg, "train"),
        eval=es,
        seed=int(seed),
    )


def build_scenarios(cfg: DictConfig) -> tuple[Any, ...]:
    """The selected scenarios (``scenario=[nominal,wind,...]``), in the order selected."""
    from pimpcs.scenarios import Scenario

    node = OmegaConf.select(cfg, "scenario")
    if not node:
        raise ConfigError(
            f"scenario is empty: select at least one of {_choices('scenario')}, "
            f"e.g. scenario=[nominal,wind]"
        )
    out = []
    for name, sc in node.items():
        d = OmegaConf.to_container(sc, resolve=True)
        if not isinstance(d, dict):
            raise ConfigError(f"scenario.{name} must be a mapping of settings, got {d!r}")
        d.setdefault("name", name)
        if d["name"] != name:
            raise ConfigError(f"scenario.{name}.name={d['name']!r} must equal its key {name!r}")
        try:
            out.append(Scenario(**d))
        except TypeError as e:
            raise ConfigError(f"invalid 'scenario.{name}': {e}") from None
        except ValueError as e:
            raise ConfigError(str(e)) from None
    return tuple(out)


def build_eval(cfg: DictConfig) -> Any:
    """Evaluation settings: scenarios, the val/test splits, test cases, timing and plots."""
    from pimpcs.evaluate import EvalSettings
    from pimpcs.scenarios import SplitSettings

    ev = OmegaConf.select(cfg, "eval")
    if ev is None:
        raise ConfigError("missing config key 'eval'")
    scenarios = build_scenarios(cfg)
    splits = {}
    for split in ("val", "test"):
        node = ev.get(split)
        if node is None or set(node.keys()) - {"n", "seed"}:
            raise ConfigError(f"eval.{split} must be {{n: <int>, seed: <int>}}, got {node}")
        for k in ("n", "seed"):
            v = node.get(k)
            if not isinstance(v, int) or isinstance(v, bool) or v < (1 if k == "n" else 0):
                valid = "an integer >= 1" if k == "n" else "an integer >= 0"
                raise ConfigError(f"eval.{split}.{k}={v!r} is invalid: it must be {valid}")
        splits[split] = SplitSettings(n=int(node.n), seed=int(node.seed))
    try:
        return EvalSettings(
            scenarios=scenarios,
            val=splits["val"],
            test=splits["test"],
            test_cases=tuple(tuple(c) for c in ev.get("test_cases", [])),
            timing_runs=int(ev.get("timing_runs", 3)),
            plots=bool(ev.get("plots", True)),
        )
    except (ValueError, TypeError) as e:
        raise ConfigError(f"invalid 'eval': {e}") from None


def build_benchmark(cfg: DictConfig) -> tuple[RunSpec, Path, Path, str]:
    """``python -m pimpcs.benchmark``: the run spec, the controller folder, the output, split."""
    spec = build_spec(cfg)
    raw = OmegaConf.select(cfg, "controller_dir")
    if raw is None:
        raise ConfigError(
            "controller_dir is required: controller_dir=DIR (controller.pt + system.json)"
        )
    d = Path(to_absolute_path(str(raw)))
    for f in ("controller.pt", "system.json"):
        if not (d / f).is_file():
            raise ConfigError(f"controller_dir={raw}: {d / f} does not exist")
    split = OmegaConf.select(cfg, "split")
    if split not in ("val", "test"):
        raise ConfigError(f"split={split!r} is not one of ['val', 'test']")
    out = OmegaConf.select(cfg, "out")
    out = Path(to_absolute_path(str(out))) if out else d / "benchmark.json"
    return spec, d, out, str(split)
