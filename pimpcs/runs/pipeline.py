"""One PI-MPCS run as pure stages: data -> P -> auxiliary states -> train -> evaluate.

Stages take the validated :class:`~pimpcs.config.RunSpec` and an artifact cache;
logging is injected as callbacks, so the pipeline knows nothing of MLflow or Hydra."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from pimpcs.analysis.table_i import TABLE_I
from pimpcs.config import Built, RunSpec
from pimpcs.evaluation.benchmark import mpc_rollouts
from pimpcs.evaluation.evaluate import EvalResult, SurrogatePolicy, evaluate
from pimpcs.expert.data import Dataset, ExpertRollouts, expert_rollouts
from pimpcs.expert.feasibility import filter_dataset
from pimpcs.expert.mpc import for_workers
from pimpcs.learn.aggregate import RoundCallback, aggregate
from pimpcs.learn.auxiliary import AuxSettings, sample_aux
from pimpcs.learn.lyapunov import LyapunovFit, fit_P
from pimpcs.learn.train import EpochCallback, TrainResult, train, train_ensemble
from pimpcs.util.cache import ArtifactCache
from pimpcs.util.interrupts import call_interruptibly
from pimpcs.util.progress import quiet

log = logging.getLogger(__name__)


@dataclass
class Stages:
    rollouts: ExpertRollouts
    dataset: Dataset
    data_key: str
    fit: LyapunovFit | None
    rounds: list[dict[str, float]]  # per aggregation round: growth and expert cost


def load_data(
    f: Built, cache: ArtifactCache, filter: str = "none"
) -> tuple[ExpertRollouts, Dataset, str, dict[str, float]]:
    """D for the composed dynamics, expert and initial states (from the cache when present),
    its infeasible successors handled by ``filter`` (:mod:`pimpcs.expert.feasibility`).

    Returns the rollouts, D, D's key (the cache entry, plus the filter) and the filter report.
    """
    system = f.learner_system  # the plant's, or its state and disturbance (learner.inputs)
    r, entry, hit = expert_rollouts(
        cache, system, f.expert, f.sim, f.start_states.states(), f.n_jobs, desc="dataset D"
    )
    log.info(
        "dataset D: %d trajectories (%s cache %s)", len(r.s0), "from" if hit else "new", entry.name
    )
    if len(r.failed_trajectories):
        log.warning("D has %d trajectories with failed solves", len(r.failed_trajectories))
    d, report = filter_dataset(r, filter, system, cache, f.expert, f.sim, f.n_jobs)
    key = entry.name if filter == "none" else f"{entry.name}-{filter}"
    return r, d, key, report


def subset_trajectories(d: Dataset, key: str, n: int, seed: int) -> tuple[Dataset, str]:
    """``n`` of D's trajectories, chosen with ``seed`` (ValueError if D has fewer), and the
    subset's key (D's, plus ``-n<n>s<seed>``)."""
    trajs = np.unique(d.traj)
    if n > len(trajs):
        raise ValueError(f"data.trajectories={n} is invalid: D has {len(trajs)} trajectories")
    pick = np.random.default_rng([seed, 1618]).choice(trajs, size=n, replace=False)
    keep = np.isin(d.traj, pick)
    sub = Dataset(d.s[keep], d.u_c[keep], d.s_plus[keep], d.traj[keep], d.k[keep])
    return sub, f"{key}-n{n}s{seed}"


def hull_points(r: ExpertRollouts, system: Any = None) -> np.ndarray:
    """The plant states of the unfiltered D: what the benchmark's OOD scenarios are outside
    of (the first ``system.nx`` components of an augmented state)."""
    nx = r.states.shape[-1] if system is None else system.nx
    return r.states[:, :-1, :nx].reshape(-1, nx)


def lyapunov_profile(spec: RunSpec, cache: ArtifactCache, d: Dataset, data_key: str):
    """P fitted on D, cached by the dataset's key and the fit settings.

    A learner that carries the disturbance estimate (``learner.inputs=disturbance``): P is fitted
    on the plant's states of D and extended by ``eps I`` on the disturbance, ``V(s, d) = s' P_s s
    + eps |d|^2``. ``d`` is constant along the model, so that term cancels in every decrease (L3
    asks the plant's profile to decrease, as for the plain surrogate), and a fit over ``(s, d)``
    is ill-conditioned (the disturbance spans 0..30 rad/s^2, the profile's features its square).
    """
    nz = d.s.shape[1]  # D's states: the plant's, or the plant's and the disturbance
    f = getattr(spec, "foundation", None)  # (a spec of the Lyapunov settings alone: the plant's)
    nx = f.system.nx if f is not None else nz

    def produce() -> LyapunovFit:
        fit = call_interruptibly(fit_P, d.s[:, :nx], d.s_plus[:, :nx], spec.lyapunov)
        if nz > nx:
            P = np.zeros((nz, nz))
            P[:nx, :nx] = fit.P
            P[nx:, nx:] = spec.lyapunov.eps * np.eye(nz - nx)
            fit = LyapunovFit(P, fit.objective, fit.decrease_rate, fit.solve_s, fit.status)
        return fit

    def save(fit: LyapunovFit, path: Path) -> None:
        np.save(path / "P.npy", fit.P)
        meta = {k: getattr(fit, k) for k in ("objective", "decrease_rate", "solve_s", "status")}
        (path / "fit.json").write_text(json.dumps(meta))

    def load(path: Path) -> LyapunovFit:
        return LyapunovFit(P=np.load(path / "P.npy"), **json.loads((path / "fit.json").read_text()))

    def validate(fit: LyapunovFit) -> None:
        """A damaged P (bytes intact or not) must not reach training: V = s'Ps needs P > 0."""
        P = np.asarray(fit.P)
        if P.ndim != 2 or P.shape[0] != P.shape[1] or not np.issubdtype(P.dtype, np.floating):
            raise ValueError(f"P has shape {P.shape}, dtype {P.dtype}: not a square float matrix")
        if not np.isfinite(P).all():
            raise ValueError("P has non-finite entries")
        if np.abs(P - P.T).max() > 1e-9 * np.abs(P).max():
            raise ValueError("P is not symmetric")
        try:
            np.linalg.cholesky(P)
        except np.linalg.LinAlgError:
            raise ValueError("P is not positive definite (Cholesky failed)") from None
        if np.linalg.eigvalsh(P).min() <= 0:
            raise ValueError("P is not positive definite (smallest eigenvalue <= 0)")

    fit, entry, hit = cache.get_or_create(
        "lyapunov",
        {"data": data_key, "settings": spec.lyapunov},
        produce,
        save,
        load,
        validate,
    )
    log.info(
        "Lyapunov profile P (%s cache): V decreases on %.4f of the pairs of D, objective %.3g",
        "from" if hit else "new",
        fit.decrease_rate,
        fit.objective,
    )
    return fit


def _train(spec: RunSpec, d: Dataset, fit: LyapunovFit, on_epoch=None, epochs=None, quiet=False):
    """The run's training on ``d`` (its aux states drawn from ``d``'s box)."""
    ts = spec.train if epochs is None else replace(spec.train, epochs=epochs)
    system = spec.foundation.learner_system
    aux = sample_aux(d.s, spec.aux, spec.seed, system) if spec.loss_set.uses_aux else None
    res = train(
        d,
        system,
        spec.loss_set,
        spec.model,
        ts,
        spec.seed,
        P=fit.P if spec.loss_set.needs_P else None,
        aux=aux,
        on_epoch=on_epoch,
        show_progress=not quiet,
        kernel_cache=str(spec.foundation.cache_dir),
    )
    return res, aux


def robust_data(
    spec: RunSpec,
    cache: ArtifactCache,
    d: Dataset,
    key: str,
    fit: LyapunovFit,
    on_round: RoundCallback | None = None,
) -> tuple[Dataset, list[dict[str, float]]]:
    """D grown by perturbed expert rollouts and DAgger rounds (:mod:`pimpcs.learn.aggregate`)."""
    f, ds = spec.foundation, spec.data
    if not ds.robust:
        return d, []
    lspec = spec
    if ds.learner is not None:  # a fixed learner: every controller trains on the same rounds
        terms, uses_aux = TABLE_I[ds.learner]
        aux = (spec.aux if spec.aux.enabled else AuxSettings()) if uses_aux else spec.aux
        name = "_".join(x.lower().replace("~", "aux") for x in terms)  # conf/loss_set's name
        # the run's weights and loss forms, the learner's terms
        lspec = replace(spec, loss_set=replace(spec.loss_set, name=name, terms=terms), aux=aux)
    learner = {
        "loss_set": lspec.loss_set,
        "model": spec.model,
        "train": {k: v for k, v in vars(spec.train).items() if k not in ("threads", "epochs")},
        "aux": lspec.aux if lspec.loss_set.uses_aux else None,
        "seed": spec.seed,
        "lyapunov": spec.lyapunov if lspec.loss_set.needs_P else None,
    }

    def fit_policy(data: Dataset, epochs: int) -> SurrogatePolicy:
        return SurrogatePolicy(_train(lspec, data, fit, epochs=epochs, quiet=True)[0].model)

    return aggregate(
        cache, d, key, f.system, f.expert, f.sim, ds, spec.data_scenarios, learner,
        fit_policy, f.n_jobs, on_round, learner=f.learner,
    )  # fmt: skip


@dataclass
class Prepared:
    """What every seed of a run shares before training: D (grown, if robust), P, the report."""

    rollouts: ExpertRollouts
    d: Dataset
    key: str
    report: dict[str, float]
    fit: LyapunovFit
    rounds: list[dict[str, float]]
    # waits for the MPC's test-split episodes produced in the background (see
    # :func:`references_in_background`); a no-op once they are done or where none were started
    references: Callable[[], None] = lambda: None


def references_in_background(spec: RunSpec, cache: ArtifactCache, r: ExpertRollouts):
    """Start the MPC on the evaluation's test-split episodes on a background thread, into the
    cache, while P is fitted and the network trained (they depend on D only through the OOD
    scenario's hull); returns the function that waits for them and re-raises their error.

    The longest stage of a first run (the MPC on 1,000 episodes) then fills the core the P fit
    and the training leave idle (Clarabel and the compiled training step use one). Started
    only where it is safe and useful: several loky workers (the thread's own work is then
    CasADi-free: the episodes are drawn and the expert's solver built here first), no robust
    data (DAgger's rounds use the same pool), and an episode set not yet in the cache."""
    f = spec.foundation
    if f.n_jobs < 2 or f.backend != "loky" or spec.data.robust or spec.eval.per_seed:
        return lambda: None  # per_seed: each seed's own episodes, its MPC run in evaluate
    cases = spec.eval.draw(f.system, f.sim, hull_points(r, f.system))["test"]
    for_workers(f.system, f.expert, str(cache.root))  # the build, on this thread
    out: dict[str, BaseException] = {}

    def work() -> None:
        t0 = time.perf_counter()
        try:
            with quiet():
                for c in cases:
                    mpc_rollouts(cache, f.system, f.expert, f.sim, c, f.n_jobs)
        except BaseException as e:  # re-raised by the waiter
            out["error"] = e
            return
        log.info(
            "MPC references: %d scenarios' test episodes in %.1f s (in the background)",
            len(cases),
            time.perf_counter() - t0,
        )

    t = threading.Thread(target=work, daemon=True, name="pimpcs-references")
    t.start()

    def wait() -> None:
        while t.is_alive():
            t.join(0.05)  # short slices: a SIGINT/SIGTERM is handled at once
        if "error" in out:
            raise out["error"]

    return wait


def prepare(spec: RunSpec, cache: ArtifactCache, on_round: RoundCallback | None = None) -> Prepared:
    f = spec.foundation
    rollouts, d0, key, report = load_data(f, cache, spec.data.filter)
    references = references_in_background(spec, cache, rollouts)
    if spec.data.trajectories is not None:  # the data-efficiency study: a subset of D
        d0, key = subset_trajectories(
            d0, key, spec.data.trajectories, spec.data.subset_seed_of(spec.seed)
        )
        log.info("D subset: %d trajectories, %d tuples (%s)", spec.data.trajectories, len(d0), key)
    fit = lyapunov_profile(spec, cache, d0, key)
    d, rounds = robust_data(spec, cache, d0, key, fit, on_round)
    return Prepared(rollouts, d, key, report, fit, rounds, references)


def train_together(specs: list[RunSpec], prep: Prepared) -> list[tuple[TrainResult, Any]]:
    """The runs ``specs`` trained as one stacked ensemble (:func:`train_ensemble`).

    They may differ in their seed and controller (loss set and auxiliary set: the ablation's
    rows), nothing else. ValueError where ensemble training is not the same as training each
    alone: robust data (D then depends on the seed), or runs that differ in more.
    """
    s0 = specs[0]
    for sp in specs[1:]:
        if replace(sp, seed=s0.seed, loss_set=s0.loss_set, aux=s0.aux) != s0:
            raise ValueError(
                "ensemble: the runs differ in more than their seed and controller (loss set, "
                "auxiliary set)"
            )
    if s0.data.robust:
        raise ValueError(
            "ensemble_seeds: robust data (DAgger, DART, perturbed rollouts) depends on the seed; "
            "train those runs one by one"
        )
    system = s0.foundation.learner_system
    # each run's own auxiliary states, as _train draws them
    auxs = [
        sample_aux(prep.d.s, sp.aux, sp.seed, system) if sp.loss_set.uses_aux else None
        for sp in specs
    ]
    res = train_ensemble(
        prep.d,
        system,
        [sp.loss_set for sp in specs],
        s0.model,
        s0.train,
        [sp.seed for sp in specs],
        P=prep.fit.P if any(sp.loss_set.needs_P for sp in specs) else None,
        aux=auxs,
        kernel_cache=str(s0.foundation.cache_dir),
    )
    return list(zip(res, auxs))


def finish(
    spec: RunSpec, cache: ArtifactCache, prep: Prepared, res: TrainResult, aux: Any
) -> tuple[Stages, TrainResult, EvalResult, dict[str, Any]]:
    """Evaluate a trained run and summarise it."""
    f = spec.foundation
    rollouts, d, fit, rounds, report = prep.rollouts, prep.d, prep.fit, prep.rounds, prep.report
    prep.references()  # the MPC's test episodes, if still being produced in the background
    log.info(
        "trained %s (seed %d) in %.1f s: final %s",
        spec.loss_set.name,
        spec.seed,
        res.wall_s,
        {k: f"{v:.4g}" for k, v in res.history[-1].items()},
    )
    ev = evaluate(
        res.model,
        fit.P,
        f.system,
        f.sim,
        f.expert,
        spec.eval,
        cache,
        hull_points(rollouts, f.system),
        f.n_jobs,
        spec.safety,
        learner=f.learner,
        train_seed=spec.seed,
    )
    summary = {
        "lyapunov/fit_decrease_rate": fit.decrease_rate,
        "lyapunov/fit_objective": fit.objective,
        "train/wall_s": res.wall_s,
        "train/epochs": float(res.epochs),
        "data/n_aux": 0 if aux is None else len(aux),
        "data/n_tuples": len(d),
        "data/n_failed_expert_trajectories": len(rollouts.failed_trajectories),
        **{f"data/{k}": v for k, v in report.items()},
    }
    if res.best_epoch is not None:
        summary["train/best_epoch"] = float(res.best_epoch)
    if rounds:
        summary["dagger/rounds"] = sum(r["round"] > 0 for r in rounds)
        summary["dagger/total_expert_queries"] = sum(r["expert_queries"] for r in rounds)
        summary["dagger/total_wall_s"] = sum(r["wall_s"] for r in rounds)
    return Stages(rollouts, d, prep.key, fit, rounds), res, ev, summary


def run(
    spec: RunSpec,
    cache: ArtifactCache,
    on_epoch: EpochCallback | None = None,
    on_round: RoundCallback | None = None,
    prepared: Prepared | None = None,
    trained: tuple[TrainResult, Any] | None = None,
    on_history: Callable[[list[dict[str, float]]], None] | None = None,
) -> tuple[Stages, TrainResult, EvalResult, dict[str, Any]]:
    """The whole run; returns the stages, the trained model, the evaluation and a summary.

    ``prepared`` / ``trained``: stages already done elsewhere (an ensemble's shared D and P,
    its member's training); its history then goes to ``on_history`` at once (one write
    instead of one per epoch), else epoch by epoch to ``on_epoch``.
    """
    prep = prepared or prepare(spec, cache, on_round)
    if trained is None:
        res, aux = _train(spec, prep.d, prep.fit, on_epoch)
    else:
        res, aux = trained
        if on_history is not None:
            on_history(res.history)
        elif on_epoch is not None:
            for epoch, terms in enumerate(res.history):
                on_epoch(epoch, terms)
    return finish(spec, cache, prep, res, aux)
