"""The whole run's settings: the foundation (system, expert, start states, cache), the
losses, the model and training, the evaluation; validated at start, before any side effect."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from hydra.utils import get_class, to_absolute_path
from omegaconf import DictConfig, ListConfig, OmegaConf

from pimpcs.config.nodes import (
    ConfigError,
    Top,
    build_node,
    check_top_level_keys,
    choices,
    section,
)
from pimpcs.config.paths import (
    Tracking,
    check_tracking,
    check_writes,
    store_sources,
    writable_dir,
    writable_file,
)
from pimpcs.config.suite import build_data, build_eval, build_safety
from pimpcs.util.ccompile import c_compiler
from pimpcs.util.outputs import Output, read_dir
from pimpcs.util.schema import check, setting


@dataclass(frozen=True)
class Learner:
    """``learner``: what the surrogate's input holds.

    ``state`` (the default): the measured state. ``disturbance``: the state and the offset-free
    expert's disturbance estimate (:mod:`pimpcs.systems.augmented`), D's disturbances drawn
    from ``|d_i| <= disturbance_bound_i`` (one per velocity state, m/s^2 or rad/s^2).
    """

    # state: the measured state | disturbance: the state and the offset-free expert's estimate
    inputs: str = setting("state", choices=("state", "disturbance"))
    # with inputs=disturbance: D's disturbances |d_i| <= bound_i, one per velocity state
    disturbance_bound: tuple[float, ...] | None = None


@dataclass
class Built:
    """The core objects the pipeline needs, built from a validated config."""

    system: Any  # the plant (pimpcs.systems.base.System)
    expert: Any
    start_states: Any  # pimpcs.expert.data.InitialStateSet: where D's trajectories start
    sim: Any
    cache_dir: Path
    n_jobs: int
    backend: str = "loky"
    ray_address: str | None = "auto"
    # the system whose state the surrogate sees (learner.inputs=disturbance: the plant's state
    # and the disturbance estimate, pimpcs.systems.augmented); None: the plant's
    learner: Any = None

    @property
    def learner_system(self) -> Any:
        """The system D, P, the losses and the exports are written for."""
        return self.system if self.learner is None else self.learner

    def parallel(self):
        """The process pool the expert's rollouts use inside (``backend``: loky or Ray)."""
        # joblib, scipy and torch are imported where used: a command's config check and --help run
        # without them (docs/development.md, Imports)
        from pimpcs.util.parallel import backend

        return backend(self.backend, self.ray_address)


def build_foundation(cfg: DictConfig) -> Built:
    """Validate and build the system, expert, D's start states, simulation and cache settings."""
    top = section(cfg, None, Top)
    cache_dir = writable_dir("cache_dir", top.cache_dir)  # not ~40 s in, with a run open
    if cache_dir.is_dir():  # the cache's groups are folders: a file in their place is no cache
        files = sorted(p.name for p in cache_dir.iterdir() if not p.is_dir() and p.name[0] != ".")
        if files:
            raise ConfigError(
                f"cache_dir={top.cache_dir!r} is invalid: {cache_dir} holds files where the "
                f"cache keeps its folders ({', '.join(files[:5])}); it is not a pimpcs cache "
                "(or was damaged): move them away or give another cache_dir"
            )
    if top.backend == "ray":  # an explicit address where nothing listens: before any work
        from pimpcs.util.parallel import RayUnreachable, check_ray_reachable

        try:
            check_ray_reachable(top.ray_address, "ray_address")
        except RayUnreachable as e:
            raise ConfigError(str(e)) from None
    system = build_system(cfg)
    try:
        expert = build_node(cfg, "expert").for_system(system)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if expert.backend == "generated":  # asked for explicitly: never quietly interpreted
        try:
            c_compiler()
        except RuntimeError as e:
            raise ConfigError(
                f"expert.backend=generated is invalid here: {e}; give expert.backend=auto "
                "(generated where a compiler is found) or interpreted"
            ) from None
    learner = build_learner(cfg, system, expert)
    try:
        start_states = build_node(cfg, "start_states").for_system(learner or system)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return Built(
        learner=learner,
        system=system,
        expert=expert,
        start_states=start_states,
        sim=build_node(cfg, "sim"),
        cache_dir=cache_dir,
        n_jobs=top.n_jobs,
        backend=top.backend,
        ray_address=top.ray_address,
    )


def build_learner(cfg: DictConfig, system: Any, expert: Any) -> Any:
    """``learner.inputs=disturbance``: the augmented system the surrogate is trained on (None
    for the plain state-feedback surrogate)."""
    from pimpcs.systems.augmented import DisturbanceAugmented

    node = OmegaConf.select(cfg, "learner")
    learner_settings = section(cfg, "learner", Learner) if node is not None else Learner()
    if learner_settings.inputs == "state":
        return None
    if not expert.disturbance_model:
        raise ConfigError(
            "learner.inputs=disturbance carries the offset-free expert's disturbance estimate: "
            "it needs expert=offset_free (expert.disturbance_model=true)"
        )
    if learner_settings.disturbance_bound is None:
        raise ConfigError(
            "learner.inputs=disturbance needs learner.disturbance_bound: one bound per "
            f"velocity state of {system.name} (see conf/experiment/offset_free_surrogate.yaml)"
        )
    try:
        return DisturbanceAugmented(
            base=system, bound=tuple(map(float, learner_settings.disturbance_bound))
        )
    except ValueError as e:
        raise ConfigError(str(e)) from None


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
    system = build_node(cfg, "dynamics")
    if not isinstance(system, System):
        raise ConfigError(f"dynamics must be a system config; valid: {choices('dynamics')}")
    return system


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
    verify: Any = None  # pimpcs.verification.settings.VerifySettings: the proof stage


def _build_losses(cfg: DictConfig, foundation: Built) -> tuple[Any, Any]:
    """``(lyapunov, loss_set)``: the Lyapunov settings on the plant's states and the loss set
    (its terms, the loss forms and the weights)."""
    from pimpcs.learn.losses import LossForms, LossSet, Weights, term_from_label

    w = section(cfg, "weights", Weights)
    check_tracking(section(cfg, "tracking", Tracking, skip=("tags",)))
    ls_node = OmegaConf.select(cfg, "loss_set")
    if ls_node is None or "terms" not in ls_node:
        raise ConfigError(f"loss_set must name its terms; valid loss sets: {choices('loss_set')}")
    try:  # before loss_forms, whose L3 margin is lyapunov.decrease
        # P is the plant's profile (an augmented learner's P: pimpcs.runs.pipeline)
        lyap = build_node(cfg, "lyapunov").for_states(foundation.system.nx)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    forms = build_node(cfg, "loss_forms")
    if not isinstance(forms, LossForms):
        raise ConfigError(f"loss_forms must be a loss forms config; valid: {choices('loss_forms')}")
    try:
        loss_set = LossSet(
            forms=forms,
            name=str(ls_node.get("name", "custom")),
            terms=tuple(term_from_label(str(t)) for t in ls_node.terms),  # L3_aux: L3~
            w1=w.w1,
            w2=w.w2,
            w3=w.w3,
            w4=w.w4,
        )
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return lyap, loss_set


def _build_aux(cfg: DictConfig, foundation: Built, loss_set: Any) -> Any:
    """The auxiliary sampler, checked against the learner's states and the loss set's terms."""
    from pimpcs.learn.auxiliary import AuxSettings

    aux = build_node(cfg, "aux")
    if not isinstance(aux, AuxSettings):
        raise ConfigError(f"aux must be an auxiliary sampler config; valid: {choices('aux')}")
    try:
        aux.for_system(foundation.learner_system)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if loss_set.uses_aux and not aux.enabled:
        raise ConfigError(
            f"loss_set={loss_set.name} uses {[t for t in loss_set.terms if t.endswith('~')]} "
            f"which need auxiliary states, but aux=none; pick aux from "
            f"{[c for c in choices('aux') if c != 'none']} or a loss set without '~' terms"
        )
    return aux


def _build_data(cfg: DictConfig, foundation: Built) -> tuple[Any, Any, int]:
    """``(data, data_scenarios, n_traj)``: the data settings, their scenarios and D's number
    of trajectories, checked against the learner and the start states."""
    data, data_scenarios = build_data(cfg, foundation.system)
    if foundation.learner is not None and data.expert_starts:
        raise ConfigError(
            f"data.expert_starts={data.expert_starts} with learner.inputs=disturbance: "
            "perturbed expert rollouts (DART, domain randomisation) for the surrogate that "
            "carries the disturbance estimate are not built; use data=plain or DAgger rounds "
            "(data=dagger)"
        )
    n_traj = len(foundation.start_states.states())
    if data.trajectories is not None and data.trajectories > n_traj:
        raise ConfigError(
            f"data.trajectories={data.trajectories} is invalid: D has {n_traj} trajectories "
            f"(start_states={foundation.start_states.kind}); use 1..{n_traj} or null"
        )
    return data, data_scenarios, n_traj


def _build_safety(cfg: DictConfig, foundation: Built) -> Any:
    """The safety settings; the filter is refused for a learner that takes the estimate."""
    safety = build_safety(cfg)
    if foundation.learner is not None and safety.enabled:
        raise ConfigError(
            "safety=filter with learner.inputs=disturbance: the filtered surrogate that carries "
            "the disturbance estimate is not evaluated; use safety=none"
        )
    return safety


def build_spec(cfg: DictConfig) -> RunSpec:
    """Validate the whole config and build the run's dataclasses (no side effects)."""
    check_top_level_keys(cfg)
    foundation = build_foundation(cfg)
    seed = section(cfg, None, Top).seed
    lyap, loss_set = _build_losses(cfg, foundation)
    aux = _build_aux(cfg, foundation, loss_set)
    eval_settings = build_eval(cfg, foundation.system)
    data, data_scenarios, n_traj = _build_data(cfg, foundation)
    safety = _build_safety(cfg, foundation)
    spec = RunSpec(
        foundation=foundation,
        lyapunov=lyap,
        loss_set=loss_set,
        aux=aux,
        model=build_node(cfg, "model"),
        train=build_node(cfg, "train"),
        eval=eval_settings,
        seed=seed,
        data=data,
        data_scenarios=data_scenarios,
        safety=safety,
        verify=_build_verify(cfg, foundation),
    )
    seeds, controllers = build_ensemble(cfg, spec)
    spec = replace(spec, ensemble_seeds=seeds, ensemble_controllers=controllers)
    _check_training_split(spec, data.trajectories or n_traj)
    _check_model_fits(spec)
    return spec


def _build_verify(cfg: DictConfig, foundation: Built) -> Any:
    """The proof stage's settings (None where the config has no ``verify`` node)."""
    if OmegaConf.select(cfg, "verify") is None:
        return None
    v = build_node(cfg, "verify")
    if v.enabled and foundation.learner is not None:
        raise ConfigError(
            "verify.enabled=true with learner.inputs=disturbance: the proof covers a controller "
            "of the plant's state only (its closed loop under the nominal model); use "
            "verify.enabled=false"
        )
    act = OmegaConf.select(cfg, "model.activation")
    if v.enabled and act is not None:
        from pimpcs.verification.enclosure import ACTS

        if act not in ACTS:  # refused now, not after training
            raise ConfigError(
                f"verify.enabled=true with model.activation={act}: the proof stage encloses "
                f"{', '.join(ACTS)}; use one of them or verify.enabled=false"
            )
    return v


def _check_training_split(spec: RunSpec, n_traj: int) -> None:
    """train.val_fraction holds out whole trajectories of D: at least one must be left."""
    vf = spec.train.val_fraction
    if vf > 0 and max(1, round(vf * n_traj)) >= n_traj:
        raise ConfigError(
            f"train.val_fraction={vf} is invalid: it holds out "
            f"{max(1, round(vf * n_traj))} of D's {n_traj} trajectories, leaving none to train "
            f"on; give a smaller fraction or more trajectories"
        )


def _check_model_fits(spec: RunSpec) -> None:
    """The networks' training memory (weights, gradients, Adam's two moments, and a batch's
    activations forward and back), estimated before anything is allocated, against half of
    this machine's memory."""
    from pimpcs.learn.model import parameter_count

    sys_ = spec.foundation.learner_system
    m = spec.model
    members = max(1, len(spec.ensemble_seeds)) * max(1, len(spec.ensemble_controllers))
    n_params = parameter_count(m, sys_.nx, sys_.nu) * members
    width = 8 if spec.train.dtype == "float64" else 4
    act = spec.train.batch_size * m.hidden * m.depth * members * 3
    need = (4 * n_params + act) * width
    have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > have / 2:
        raise ConfigError(
            f"model.hidden={m.hidden}, model.depth={m.depth} is invalid: {members} network(s) "
            f"of {n_params // members:,} parameters need about {need / 2**30:.1f} GiB to train "
            f"(batch {spec.train.batch_size}), more than half of this machine's "
            f"{have / 2**30:.1f} GiB; give a smaller network or train.batch_size"
        )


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
        valid = choices("controller")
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
    why = ensemble_refusal(spec)
    if why:
        key = "ensemble_seeds" if raw is not None else "ensemble_controllers"
        val = list(seeds) if raw is not None else controllers
        raise ConfigError(
            f"{key}={val} needs plain data and no early stopping ({why}): the runs would "
            f"no longer train alike; leave {key} null"
        )
    return tuple(seeds), tuple(controllers)


def ensemble_refusal(spec: RunSpec) -> str | None:
    """None where runs of ``spec`` that differ only in their seed and controller train as one
    stacked ensemble as they would one by one; else the settings that rule it out (data that
    depends on the seed, members that would stop at different epochs)."""
    t = spec.train
    per_seed_subset = spec.data.trajectories is not None and spec.data.subset_seed is None
    if (
        spec.data.robust
        or per_seed_subset
        or t.val_fraction > 0
        or t.patience is not None
        or t.lr_schedule == "plateau"
    ):
        return (
            f"data.robust={spec.data.robust}, data.subset_seed={spec.data.subset_seed} (null: "
            f"each seed its own subset), train.val_fraction={t.val_fraction}, "
            f"train.patience={t.patience}, train.lr_schedule={t.lr_schedule}"
        )
    return None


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
    raw_out = OmegaConf.select(cfg, "out")
    # checked now: a path that cannot be written would lose the whole benchmark's results
    out = writable_file("out", str(raw_out or d / BENCHMARK_JSON))
    # the controller folder's files (the controller, its exports; an earlier benchmark.json may
    # be replaced) and the stores: never overwritten by the results
    kept = tuple(f.name for f in d.iterdir() if f.name != BENCHMARK_JSON)
    check_writes(
        [Output("out", str(raw_out or f"{raw}/{BENCHMARK_JSON} (the default)"), out)],
        [
            read_dir("controller_dir", str(raw), d, kept),
            *store_sources(str(spec.foundation.cache_dir), _tracking_uri(cfg), "tracking.uri"),
        ],
    )
    return spec, d, out, str(split)


BENCHMARK_JSON = "benchmark.json"  # the benchmark's results beside the controller by default


def _tracking_uri(cfg: DictConfig) -> str | None:
    uri = OmegaConf.select(cfg, "tracking.uri")
    return None if uri is None else str(uri)
