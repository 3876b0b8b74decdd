"""Config at the edge: validate the composed Hydra config and build the core dataclasses.

Every check names the key, the bad value and the valid choices, so a bad config fails at start,
before any run is opened or any cache entry is written.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from hydra.utils import get_class, to_absolute_path
from omegaconf import DictConfig, ListConfig, OmegaConf

from pimpcs.util.schema import check, setting


class ConfigError(ValueError):
    """A user-facing configuration error."""


def _build(cfg: DictConfig, key: str) -> Any:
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

    seed: int = setting(0, ge=0)
    n_jobs: int = setting(2, ge=1)
    backend: str = setting("loky", choices=("loky", "ray"))
    ray_address: str | None = "auto"
    cache_dir: str = ".cache/pimpcs"
    run_name: str | None = None


@dataclass(frozen=True)
class Weights:
    """``w1 L1 + w2 L2 + w3 L3 + w4 L4``; a term is used only if the loss set names it."""

    l1: float = setting(1.0, ge=0)
    l2: float = setting(1000.0, ge=0)
    l3: float = setting(1.0, ge=0)
    l4: float = setting(100.0, ge=0)


TRACKING_SCHEMES = ("sqlite", "http", "https", "postgresql", "postgresql+psycopg2", "mysql")


@dataclass(frozen=True)
class Tracking:
    """MLflow tracking; the URI is checked here so a bad one fails before any run exists."""

    enabled: bool = True
    uri: str | None = None
    experiment: str = "pimpcs"
    parent_run_id: str | None = None
    register_model: str | None = None  # also a version of this registered model (the registry)


def _section(cfg: DictConfig, key: str | None, cls: type, skip: tuple[str, ...] = ()) -> Any:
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


def check_tracking(t: Tracking) -> None:
    """A URI MLflow can use, and for SQLite a directory that exists and is writable."""
    if t.uri is None:
        return
    scheme = t.uri.split("://", 1)[0] if "://" in t.uri else ""
    if scheme not in TRACKING_SCHEMES:
        raise ConfigError(
            f"tracking.uri={t.uri!r} is invalid: its scheme must be one of "
            f"{list(TRACKING_SCHEMES)} (e.g. sqlite:////abs/path/mlflow.db or http://host:5000)"
        )
    if scheme == "sqlite":
        path = Path(to_absolute_path(t.uri[len("sqlite:///") :]))
        if path.exists() and not path.is_file():
            raise ConfigError(f"tracking.uri={t.uri!r} is invalid: {path} is not a file")
        try:  # the real test of a writable directory (root passes os.access on /proc)
            with tempfile.TemporaryFile(dir=path.parent):
                pass
        except OSError as e:
            raise ConfigError(
                f"tracking.uri={t.uri!r} is invalid: cannot create files in {path.parent} "
                f"({e.strerror}); give a writable path, e.g. sqlite:////abs/dir/mlflow.db"
            ) from None
        from pimpcs.experiments.tracking import ForeignStore, check_store

        try:  # an Optuna study or any other program's database: MLflow must not touch it
            check_store(f"sqlite:///{path}", value=t.uri)
        except ForeignStore as e:
            raise ConfigError(str(e)) from None


def writable_dir(key: str, value: str) -> Path:
    """``value`` as an absolute directory this process can create files in, checked by creating
    a temporary file in it or, where it does not exist yet, in its nearest existing ancestor
    (where its folders would be made: root passes ``os.access`` everywhere, even under /proc).
    Nothing is created, so concurrent first users of a new directory never race with the
    check. ConfigError names ``key`` otherwise."""
    d = Path(to_absolute_path(str(value)))
    if d.exists() and not d.is_dir():
        raise ConfigError(f"{key}={value!r} is invalid: {d} is not a directory")
    p = d
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise ConfigError(f"{key}={value!r} is invalid: {p} is not a directory")
    try:
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as e:
        raise ConfigError(
            f"{key}={value!r} is invalid: cannot create files in {p} ({e.strerror}); "
            f"give a writable directory"
        ) from None
    return d


def writable_file(key: str, value: str) -> Path:
    """``value`` as a file path that can be written: not a directory, its folder writable."""
    f = Path(to_absolute_path(str(value)))
    if f.is_dir():
        raise ConfigError(f"{key}={value!r} is invalid: {f} is a directory; give a file path")
    if f.exists():
        try:
            with open(f, "a"):
                pass
        except OSError as e:
            raise ConfigError(
                f"{key}={value!r} is invalid: cannot write {f} ({e.strerror})"
            ) from None
        return f
    writable_dir(key, str(f.parent))
    return f


@dataclass(frozen=True)
class Cert:
    """``cert``: the statistical certificate's confidence and the bound to size a test for."""

    delta: float = setting(0.05, gt=0, lt=1)
    target: float = setting(0.95, gt=0, lt=1)


@dataclass
class Built:
    """The core objects the pipeline needs, built from a validated config."""

    dynamics: Any
    expert: Any
    dataset: Any
    sim: Any
    cache_dir: Path
    n_jobs: int
    backend: str = "loky"
    ray_address: str | None = "auto"

    def parallel(self):
        """The process pool the expert's rollouts use inside (``backend``: loky or Ray)."""
        from pimpcs.util.parallel import backend

        return backend(self.backend, self.ray_address)


def build_foundation(cfg: DictConfig) -> Built:
    """Validate and build dynamics, expert, dataset, simulation and cache settings."""
    top = _section(cfg, None, Top)
    cache_dir = writable_dir("cache_dir", top.cache_dir)  # not ~40 s in, with a run open
    if top.backend == "ray":  # an explicit address where nothing listens: before any work
        from pimpcs.util.parallel import RayUnreachable, check_ray_reachable

        try:
            check_ray_reachable(top.ray_address, "ray_address")
        except RayUnreachable as e:
            raise ConfigError(str(e)) from None
    system = build_system(cfg)
    try:
        expert = _build(cfg, "expert").for_system(system)
        dataset = _build(cfg, "dataset").for_system(system)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return Built(
        dynamics=system,
        expert=expert,
        dataset=dataset,
        sim=_build(cfg, "sim"),
        cache_dir=cache_dir,
        n_jobs=top.n_jobs,
        backend=top.backend,
        ray_address=top.ray_address,
    )


def build_system(cfg: DictConfig) -> Any:
    """``dynamics=<name>``: the plant, any :class:`~pimpcs.systems.base.System` subclass."""
    from pimpcs.systems.base import System

    node = OmegaConf.select(cfg, "dynamics")
    target = node.get("_target_") if node is not None else None
    if isinstance(target, str) and not target.startswith("pimpcs."):
        # a user's own system (README: bring your own system): any importable System subclass
        raw = OmegaConf.to_container(node, resolve=True)
        raw.pop("_target_")
        try:
            cls = get_class(target)
        except Exception as e:
            raise ConfigError(f"dynamics._target_={target!r} cannot be imported: {e}") from None
        if not (isinstance(cls, type) and issubclass(cls, System)):
            raise ConfigError(f"dynamics._target_={target!r} is not a pimpcs System subclass")
        try:
            return cls(**check(cls, raw, "dynamics"))
        except ValueError as e:
            raise ConfigError(str(e)) from None
    sys = _build(cfg, "dynamics")
    if not isinstance(sys, System):
        raise ConfigError(f"dynamics must be a system config; valid: {_choices('dynamics')}")
    return sys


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
    safety: Any = None  # pimpcs.evaluation.safety.SafetySettings: the runtime filter
    data: Any = None  # pimpcs.learn.aggregate.DataSettings: DAgger, DART, domain randomisation
    data_scenarios: tuple[Any, ...] = ()  # the training-time perturbations it names
    ensemble_seeds: tuple[int, ...] = ()  # train these seeds together (pimpcs.learn.train)
    ensemble_controllers: tuple[str, ...] = ()  # ... and these controllers (conf/controller)


def _choices(group: str) -> list[str]:
    d = Path(__file__).resolve().parents[2] / "conf" / group
    return sorted(p.relative_to(d).with_suffix("").as_posix() for p in d.rglob("*.yaml"))


def build_spec(cfg: DictConfig) -> RunSpec:
    """Validate the whole config and build the run's dataclasses (no side effects)."""
    from pimpcs.learn.auxiliary import AuxSettings
    from pimpcs.learn.losses import LossForms, LossSet

    foundation = build_foundation(cfg)
    seed = _section(cfg, None, Top).seed
    w = _section(cfg, "weights", Weights)
    check_tracking(_section(cfg, "tracking", Tracking, skip=("tags",)))
    ls_node = OmegaConf.select(cfg, "loss_set")
    if ls_node is None or "terms" not in ls_node:
        raise ConfigError(f"loss_set must name its terms; valid loss sets: {_choices('loss_set')}")
    try:  # before loss_forms, whose L3 margin is lyapunov.decrease
        lyap = _build(cfg, "lyapunov").for_states(foundation.dynamics.nx)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    forms = _build(cfg, "loss_forms")
    if not isinstance(forms, LossForms):
        raise ConfigError(
            f"loss_forms must be a loss forms config; valid: {_choices('loss_forms')}"
        )
    try:
        loss_set = LossSet(
            forms=forms,
            name=str(ls_node.get("name", "custom")),
            terms=tuple(ls_node.terms),
            w1=w.l1,
            w2=w.l2,
            w3=w.l3,
            w4=w.l4,
        )
    except ValueError as e:
        raise ConfigError(str(e)) from None
    aux = _build(cfg, "aux")
    if not isinstance(aux, AuxSettings):
        raise ConfigError(f"aux must be an auxiliary sampler config; valid: {_choices('aux')}")
    try:
        aux.for_system(foundation.dynamics)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if loss_set.uses_aux and not aux.enabled:
        raise ConfigError(
            f"loss_set={loss_set.name} uses {[t for t in loss_set.terms if t.endswith('~')]} "
            f"which need auxiliary states, but aux=none; pick aux from "
            f"{[c for c in _choices('aux') if c != 'none']} or a loss set without '~' terms"
        )
    es = build_eval(cfg)
    data, data_scenarios = build_data(cfg)
    n_traj = len(foundation.dataset.states())
    if data.trajectories is not None and data.trajectories > n_traj:
        raise ConfigError(
            f"data.trajectories={data.trajectories} is invalid: D has {n_traj} trajectories "
            f"(dataset={foundation.dataset.kind}); use 1..{n_traj} or null"
        )
    spec = RunSpec(
        foundation=foundation,
        lyapunov=lyap,
        loss_set=loss_set,
        aux=aux,
        model=_build(cfg, "model"),
        train=_build(cfg, "train"),
        eval=es,
        seed=seed,
        data=data,
        data_scenarios=data_scenarios,
        safety=build_safety(cfg),
    )
    seeds, controllers = build_ensemble(cfg, spec)
    return replace(spec, ensemble_seeds=seeds, ensemble_controllers=controllers)


def build_ensemble(cfg: DictConfig, spec: RunSpec) -> tuple[tuple[int, ...], tuple[str, ...]]:
    """``ensemble_seeds`` and ``ensemble_controllers``: null, or the seeds and controllers
    (conf/controller names) trained together as one stacked ensemble (one MLflow run each);
    only where that equals training them one by one."""
    raw = OmegaConf.select(cfg, "ensemble_seeds")
    rawc = OmegaConf.select(cfg, "ensemble_controllers")
    if raw is None and rawc is None:
        return (), ()
    seeds = list(raw) if isinstance(raw, ListConfig | list | tuple) else None
    if raw is None:
        seeds = [spec.seed]
    elif (
        not seeds or any(type(x) is not int or x < 0 for x in seeds) or len(set(seeds)) < len(seeds)
    ):
        raise ConfigError(
            f"ensemble_seeds={raw!r} is invalid: a non-empty list of distinct integer seeds "
            ">= 0, or null"
        )
    controllers: list[str] = []
    if rawc is not None:
        valid = _choices("controller")
        controllers = list(rawc) if isinstance(rawc, ListConfig | list | tuple) else []
        if (
            not controllers
            or any(c not in valid for c in controllers)
            or len(set(controllers)) < len(controllers)
        ):
            raise ConfigError(
                f"ensemble_controllers={rawc!r} is invalid: a non-empty list of distinct "
                f"controllers from {valid}, or null"
            )
    t = spec.train
    if (
        spec.data.robust
        or t.val_fraction > 0
        or t.patience is not None
        or (t.lr_schedule == "plateau")
    ):
        key = "ensemble_seeds" if raw is not None else "ensemble_controllers"
        val = list(seeds) if raw is not None else controllers
        raise ConfigError(
            f"{key}={val} needs plain data and no early stopping "
            f"(data.robust={spec.data.robust}, train.val_fraction={t.val_fraction}, "
            f"train.patience={t.patience}, train.lr_schedule={t.lr_schedule}): the runs would "
            f"no longer train alike; leave {key} null"
        )
    return tuple(seeds), tuple(controllers)


def build_safety(cfg: DictConfig) -> Any:
    """``safety=none|filter`` (conf/safety)."""
    from pimpcs.evaluation.safety import SafetySettings

    if OmegaConf.select(cfg, "safety") is None:
        return SafetySettings()
    st = _build(cfg, "safety")
    if not isinstance(st, SafetySettings):
        raise ConfigError(f"safety must be a safety config; valid: {_choices('safety')}")
    m = st.state_margin
    if (
        isinstance(m, bool)
        or not isinstance(m, int | float)
        or not m == m
        or abs(m) == float("inf")
    ):
        raise ConfigError(f"safety.state_margin={m!r} is invalid: a finite number >= 0")
    if m < 0:  # a negative margin loosens g(s) <= 0 to g(s) <= |margin|
        raise ConfigError(
            f"safety.state_margin={m!r} is invalid: must be >= 0 (it tightens the state "
            f"constraints; a negative value would loosen them)"
        )
    return st


def build_data(cfg: DictConfig) -> tuple[Any, tuple[Any, ...]]:
    """``data``: how D is grown, and the scenarios (``conf/scenario``) it draws training-time
    perturbations from: a scenario of the selected suite, or any file of that group."""
    from pimpcs.learn.aggregate import DataSettings
    from pimpcs.simulation.scenarios import Scenario

    if OmegaConf.select(cfg, "data") is None:
        return DataSettings(), (Scenario(),)
    ds = _build(cfg, "data")
    if not isinstance(ds, DataSettings):
        raise ConfigError(f"data must be a data settings config; valid: {_choices('data')}")
    try:
        system = build_system(cfg)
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
    out = []
    for name in ds.scenarios:
        if name in suite:
            node = OmegaConf.to_container(suite[name], resolve=True)
        elif name in _choices("scenario"):
            f = Path(__file__).resolve().parents[2] / "conf" / "scenario" / f"{name}.yaml"
            node = OmegaConf.to_container(OmegaConf.load(f), resolve=True)
        else:
            raise ConfigError(
                f"data.scenarios names {name!r}, which is not a scenario; valid: "
                f"{sorted(set(_choices('scenario')) | set(suite))}"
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
    from hydra.core.hydra_config import HydraConfig

    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:
        node = OmegaConf.select(cfg, "hydra.overrides.task")
        return list(node) if node is not None else []


def _no_duplicate_choices(cfg: DictConfig, group: str) -> None:
    """``group=[a,a]``: Hydra merges the two into one config entry; refuse it, naming the key."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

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


def build_scenarios(cfg: DictConfig) -> tuple[Any, ...]:
    """The selected scenarios (``scenario=[nominal,wind,...]``), in the order selected."""
    from pimpcs.simulation.scenarios import Scenario

    node = OmegaConf.select(cfg, "scenario")
    if not node:
        raise ConfigError(
            f"scenario is empty: select at least one of {_choices('scenario')}, "
            f"e.g. scenario=[nominal,wind]"
        )
    _no_duplicate_choices(cfg, "scenario")
    system = build_system(cfg)  # once: every scenario's sizes are checked against it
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


def build_eval(cfg: DictConfig) -> Any:
    """Evaluation settings: scenarios, the val/test splits, test cases, timing and plots."""
    from pimpcs.evaluation.evaluate import EvalSettings
    from pimpcs.simulation.scenarios import SplitSettings

    ev = OmegaConf.select(cfg, "eval")
    if ev is None:
        raise ConfigError("missing config key 'eval'")
    scenarios = build_scenarios(cfg)
    raw = OmegaConf.to_container(ev, resolve=True)
    try:
        splits = {}
        for split in ("val", "test"):
            node = raw.pop(split, None)
            if not isinstance(node, dict):
                raise ConfigError(f"eval.{split} must be {{n: <int>, seed: <int>}}, got {node!r}")
            key = f"eval.{split}"
            splits[split] = SplitSettings(**check(SplitSettings, node, key), key=key)
        cert = _section(cfg, "cert", Cert) if OmegaConf.select(cfg, "cert") else Cert()
        return EvalSettings(
            scenarios=scenarios, **splits, **raw, delta=cert.delta, cert_target=cert.target
        ).for_system(build_system(cfg))
    except TypeError as e:
        raise ConfigError(f"invalid 'eval': {e}") from None
    except ValueError as e:
        raise ConfigError(str(e)) from None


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
    # checked now: a path that cannot be written would lose the whole benchmark's results
    out = writable_file("out", str(out)) if out else writable_file("out", str(d / "benchmark.json"))
    return spec, d, out, str(split)
