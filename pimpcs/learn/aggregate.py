"""Robust data: expert labels on the states the learner visits (DAgger), perturbed expert
rollouts (DART and domain randomisation of the plant), each cached.

Pure imitation of expert trajectories compounds errors off the expert's path: under a steady
wind the surrogate drifts into states D never shows, and nothing there tells it what the expert
would do. The remedies:

* **DAgger** (Ross et al. 2011): train, roll the surrogate out (under training-time
  perturbations drawn from scenario configs), ask the MPC what it would do at every visited
  state, add those tuples to D and retrain. A round is cached by everything that produces it,
  so an interrupted run resumes from its last finished round.
* **DART** (Laskey et al. 2017): the expert acts under injected actuator noise; the label is its
  clean action at the state it reached.
* **Domain randomisation**: the expert plans with the nominal model while the visited states
  come from a perturbed plant (parameters, wind, a weak actuator, lag of a scenario).

Every added tuple ``(s, u_c, s+)`` carries the expert's first correction at ``s`` and, since L2
needs a successor, the *nominal* model's one-period successor under that correction: the
perturbed plant's own successor would teach L2 a model the controller is not told about
(the labelling itself: :mod:`pimpcs.learn.expert_labels`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from pimpcs.expert import MPCSettings
from pimpcs.expert.data import Dataset, expert_rollouts
from pimpcs.expert.estimation import ObservedPolicy
from pimpcs.learn.expert_labels import Labelled, before_failure, concat, label_rollouts, to_dataset
from pimpcs.simulation.metrics import safes, successes
from pimpcs.simulation.scenarios import Realization, Scenario, draw_starts
from pimpcs.simulation.simulate import SimSettings, plant_step, simulate
from pimpcs.systems.base import System
from pimpcs.util.cache import ArtifactCache
from pimpcs.util.schema import setting, validate

log = logging.getLogger(__name__)
AGGREGATE_FORMAT = 1  # bump when the logic below changes, to invalidate cached rounds
FILTERS = ("none", "drop", "project", "resolve")


@dataclass(frozen=True)
class DataSettings:
    """How D is collected beyond the paper's grid of expert rollouts (``conf/data``).

    ``scenarios`` name the training-time perturbation distributions (``conf/scenario``) that
    the perturbed expert rollouts and the learner's DAgger rollouts run under; their starts
    and realizations are drawn with ``seed`` and the round, never with a val/test seed.
    """

    scenarios: tuple[str, ...] = ("nominal",)
    # extra expert rollouts (domain randomisation under the scenarios' plant perturbations)
    expert_starts: int = setting(0, ge=0)
    # std of the executed-action noise on u_c: one value for every input, or one per input
    dart_std: tuple[float, ...] = setting((), ge=0)
    rounds: int = setting(0, ge=0)  # DAgger rounds
    starts_per_round: int = setting(100, ge=1)
    stride: int = setting(1, ge=1)  # label every stride-th visited state
    max_queries: int | None = setting(None, ge=1)  # budget of expert solves over all rounds
    round_epochs: int = setting(50, ge=1)  # epochs of the intermediate trainings
    # the rounds' learner: null = the run's own loss set; a Table I number fixes it, so that
    # every controller of an ablation trains on the same aggregated data
    learner: int | None = setting(None, choices=(1, 2, 3, 4, 5, 6, 7, 8))
    seed: int = setting(0, ge=0)
    # infeasible successors (y < 0) in the expert data: see pimpcs.expert.feasibility
    filter: str = setting("none", choices=FILTERS)
    # the data-efficiency study: keep this many of D's trajectories (a seeded choice, the same
    # for every controller and seed of a run's settings; P is fitted on them); null: all
    trajectories: int | None = setting(None, ge=1)
    # the subset's seed; null: the run's training seed (each seed its own subset, so a study
    # over seeds is one over subsets too; such runs never share an ensemble)
    subset_seed: int | None = setting(0, ge=0)

    def subset_seed_of(self, seed: int) -> int:
        """The seed that draws the subset of D for a run of training seed ``seed``."""
        return seed if self.subset_seed is None else self.subset_seed

    def __post_init__(self) -> None:
        validate(self, "data")
        if not self.scenarios:
            raise ValueError("data.scenarios is empty: name at least one, e.g. [nominal]")

    def for_system(self, system: System) -> DataSettings:
        """``dart_std`` broadcast to the system's inputs (one value, one per input, or none)."""
        d = self.dart_std
        if len(d) not in (0, 1, system.nu):
            raise ValueError(
                f"data.dart_std={list(d)} must have 0, 1 or {system.nu} entries (inputs of "
                f"{system.name}: {list(system.input_names)})"
            )
        return replace(self, dart_std=tuple(d) * (system.nu if len(d) == 1 else 1) if d else ())

    @property
    def robust(self) -> bool:
        return self.rounds > 0 or self.expert_starts > 0


def training_draws(
    scenarios: tuple[Scenario, ...],
    n: int,
    seed: int,
    stream: int,
    steps: int,
    system: System,
    hull_points: np.ndarray | None,
    plant_only: bool = False,
) -> tuple[np.ndarray, Realization]:
    """``n`` training-time episodes spread over ``scenarios`` (round robin).

    Seeded by ``(scenario seed, data seed, stream)``: a three-entry seed that no val/test
    split (two entries) shares. ``plant_only`` zeroes sensor noise and delay, for rollouts of
    the expert whose labels must belong to the true state.
    """
    counts = [n // len(scenarios) + (i < n % len(scenarios)) for i in range(len(scenarios))]
    s0s, reals = [], []
    for sc, m in zip(scenarios, counts):
        if m == 0:
            continue
        s0, real = draw_starts(sc, m, [sc.seed, seed, 7919 + stream], steps, system, hull_points)
        if plant_only:
            real.noise[:] = 0.0
            real.delay[:] = 0
        s0s.append(s0)
        reals.append(real)
    return np.concatenate(s0s), Realization.concat(reals)


def perturbed_expert_data(
    cache: ArtifactCache,
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    ds: DataSettings,
    scenarios: tuple[Scenario, ...],
    hull_points: np.ndarray,
    n_jobs: int,
) -> Labelled:
    """DART and domain randomisation: expert rollouts under the scenarios' plant perturbations
    and actuator noise; labels are the expert's clean corrections at the states reached."""
    s0, real = training_draws(
        scenarios, ds.expert_starts, ds.seed, 0, sim.steps, system, hull_points, plant_only=True
    )
    r, _, _ = expert_rollouts(
        cache, system, mpc, sim, s0, n_jobs, desc="perturbed expert rollouts", real=real,
        dart_std=ds.dart_std, dart_seed=ds.seed,
    )  # fmt: skip
    alive = before_failure(r.states[:, :-1], system) & r.solve_ok
    e, k = np.nonzero(alive)
    s = r.states[e, k]
    u = r.u_c[e, k]
    sp = plant_step(s, u, system, sim.substeps)[0]
    stats = {
        "expert_queries": float(r.solve_ok.size),
        "failed_solves": float((~r.solve_ok).sum()),
        "solve_s_total": float(r.solve_ms.sum() / 1e3),
    }
    return Labelled(s, u, sp, e, k, stats)


RoundCallback = Callable[[int, dict[str, float]], None]
Trainer = Callable[[Dataset, int], Any]  # (data, epochs) -> a batch policy (B, 6) -> (B, 2)


def _dagger_round(
    cur: Dataset,
    r: int,
    budget: int | None,
    fit_policy: Trainer,
    cache: ArtifactCache,
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    ds: DataSettings,
    scenarios: tuple[Scenario, ...],
    hull: np.ndarray,
    n_jobs: int,
    learner: System | None,
) -> Labelled:
    """One DAgger round of :func:`aggregate`: the learner trained on ``cur`` flies the round's
    training draws, the expert labels the states it visits (at most ``budget`` solves)."""
    t1 = time.perf_counter()
    policy = fit_policy(cur, ds.round_epochs)
    train_s = time.perf_counter() - t1
    s0, real = training_draws(scenarios, ds.starts_per_round, ds.seed, r, sim.steps, system, hull)
    if learner is None:
        roll = simulate(policy, s0, system, sim, real)
        states, labeller = roll.states, system
    else:  # behind the observer; the labels at the visited (s, d_hat)
        roll, states = _observed_rollouts(policy, learner, mpc, s0, system, sim, real)
        labeller = learner
    lab = label_rollouts(
        states, labeller, mpc, sim, ds.stride, budget, n_jobs,
        f"DAgger round {r} labels", str(cache.root),
    )  # fmt: skip
    lab.stats |= {
        "learner_train_s": train_s,
        "learner_success": float(successes(roll.states, system).mean()),
        "learner_safe": float(safes(roll.states, system).mean()),
    }
    return lab


def _observed_rollouts(
    policy: Any,
    learner: System,
    mpc: MPCSettings,
    s0: np.ndarray,
    system: System,
    sim: SimSettings,
    real: Any,
) -> tuple[Any, np.ndarray]:
    """The learner on ``(s, d_hat)`` behind the offset-free expert's observer: the rollouts and
    the visited ``(s, d_hat)`` (states after the last call, never labelled, keep its estimate)."""
    observed = ObservedPolicy(policy, learner, mpc)
    roll = simulate(observed, s0, system, sim, real)
    nd = learner.nx - system.nx
    est = np.zeros((len(s0), 1, nd))
    if observed.estimates:  # (B, calls, nd); no calls once every episode crashed
        est = np.stack(observed.estimates, axis=1)
    pad = roll.states.shape[1] - est.shape[1]
    est = np.concatenate([est, np.repeat(est[:, -1:], pad, axis=1)], axis=1)
    return roll, np.concatenate([roll.states, est], axis=-1)


def _check_learner_data(ds: DataSettings, learner: System | None) -> None:
    """Perturbed expert rollouts are not built for a learner that takes the estimate."""
    if learner is not None and ds.expert_starts:
        raise ValueError(
            f"data.expert_starts={ds.expert_starts} with learner.inputs=disturbance: perturbed "
            "expert rollouts for the surrogate that carries the estimate are not built; use "
            "DAgger rounds (data=dagger, data.expert_starts=0)"
        )


def _grow(d: Dataset, lab: Labelled, n_traj: int) -> tuple[Dataset, Dataset, int]:
    """``(D with lab's tuples, the tuples added, the next free trajectory index)``: each of
    ``lab``'s rollouts a new trajectory from ``n_traj`` on."""
    add = to_dataset([lab], n_traj)
    return concat(d, add), add, n_traj + len(np.unique(add.traj))


def _expert_round(
    cache: ArtifactCache, d: Dataset, n_traj: int, system: System, mpc: MPCSettings,
    sim: SimSettings, ds: DataSettings, scenarios: tuple[Scenario, ...], hull: np.ndarray,
    n_jobs: int,
) -> tuple[Dataset, int, dict[str, float]]:  # fmt: skip
    """Round 0 of :func:`aggregate`: D grown by the perturbed expert rollouts; returns ``(D, the
    next free trajectory index, the round's record)``."""
    t0 = time.perf_counter()
    extra = perturbed_expert_data(cache, system, mpc, sim, ds, scenarios, hull, n_jobs)
    d, add, n_traj = _grow(d, extra, n_traj)
    rec = {"round": 0.0, "n_dataset": float(len(d)), "added": float(len(add))}
    rec |= extra.stats | {"wall_s": time.perf_counter() - t0}
    return d, n_traj, rec


def _round_settings(
    base: dict[str, Any], ds: DataSettings, r: int, learner_key: dict[str, Any]
) -> dict[str, Any]:
    """What DAgger round ``r`` is cached by: the base data and settings, the round, the data
    settings it depends on and the learner's."""
    return base | {
        "round": r,
        "expert_starts": ds.expert_starts,
        "starts_per_round": ds.starts_per_round,
        "stride": ds.stride,
        "max_queries": ds.max_queries,
        "round_epochs": ds.round_epochs,
        "learner": learner_key,
    }


def _round_record(
    r: int, d: Dataset, add: Dataset, lab: Labelled, t0: float, hit: bool
) -> dict[str, float]:
    """DAgger round ``r``'s record: D's size, the tuples added, the round's statistics, its
    wall time since ``t0`` and whether it came from the cache."""
    rec = {"round": float(r), "n_dataset": float(len(d)), "added": float(len(add))}
    rec |= {k: float(v) for k, v in lab.stats.items()}
    rec["wall_s"] = time.perf_counter() - t0
    rec["cached"] = float(hit)
    return rec


def aggregate(
    cache: ArtifactCache,
    d: Dataset,
    data_key: str,
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    ds: DataSettings,
    scenarios: tuple[Scenario, ...],
    learner_key: dict[str, Any],
    fit_policy: Trainer,
    n_jobs: int = 2,
    on_round: RoundCallback | None = None,
    learner: System | None = None,
) -> tuple[Dataset, list[dict[str, float]]]:
    """D grown by perturbed expert rollouts and ``ds.rounds`` DAgger rounds.

    ``fit_policy(data, epochs)`` trains the learner of a round (the same loss, model and seed
    as the final training); ``learner_key`` holds every setting it depends on, so that a round
    is cached by (base data, data settings, learner settings, round) and a rerun resumes from
    the rounds already done. Returns the grown D and one record per round (round 0: the
    perturbed expert rollouts) of dataset size, expert solves, failures and wall time.

    ``learner``: the system whose state the surrogate takes where it is not the plant's
    (:class:`~pimpcs.systems.augmented.DisturbanceAugmented`): each round's learner then flies
    the plant ``system`` behind the offset-free expert's observer
    (:class:`~pimpcs.expert.estimation.ObservedPolicy`), and the expert labels the visited
    ``(s, d_hat)``: its solve from ``s`` with the learner's estimate as the known disturbance,
    the successor the augmented model's. Perturbed expert rollouts are not built for it.
    """
    _check_learner_data(ds, learner)
    base = {"format": AGGREGATE_FORMAT, "data": data_key, "sim": sim, "expert": mpc}
    base |= {"scenarios": scenarios, "dart_std": ds.dart_std, "seed": ds.seed}
    hull = d.s[:, : system.nx]  # the plant's states (of an augmented learner's D too)
    records: list[dict[str, float]] = []
    n_traj = int(d.traj.max()) + 1 if len(d) else 0
    if ds.expert_starts:
        d, n_traj, rec = _expert_round(
            cache, d, n_traj, system, mpc, sim, ds, scenarios, hull, n_jobs
        )
        records.append(rec)
        if on_round:
            on_round(0, rec)
    used = 0
    for r in range(1, ds.rounds + 1):
        budget = None if ds.max_queries is None else ds.max_queries - used
        if budget is not None and budget <= 0:
            log.info(
                "DAgger: expert budget of %d solves spent after round %d", ds.max_queries, r - 1
            )
            break
        settings = _round_settings(base, ds, r, learner_key)
        t0 = time.perf_counter()
        cur = d

        def produce(cur: Dataset = cur, r: int = r, budget: int | None = budget) -> Labelled:
            return _dagger_round(
                cur, r, budget, fit_policy, cache, system, mpc, sim, ds, scenarios, hull,
                n_jobs, learner,
            )  # fmt: skip

        lab, entry, hit = cache.get_or_create(
            "dagger_round", settings, produce, Labelled.save, Labelled.load
        )
        d, add, n_traj = _grow(d, lab, n_traj)
        used += int(lab.stats["expert_queries"])
        rec = _round_record(r, d, add, lab, t0, hit)
        records.append(rec)
        log.info(
            "DAgger round %d (%s cache %s): learner lands %.2f / safe %.2f on its training "
            "rollouts; +%d tuples -> %d; %d expert solves (%d failed)",
            r, "from" if hit else "new", entry.name, rec["learner_success"], rec["learner_safe"],
            len(add), len(d), rec["expert_queries"], rec["failed_solves"],
        )  # fmt: skip
        if on_round:
            on_round(r, rec)
    return d, records
