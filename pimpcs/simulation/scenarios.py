"""Evaluation scenarios: where the starts come from and how the simulated plant is perturbed.

A :class:`Scenario` is a distribution over episodes: an initial-state box (optionally only the
part outside the convex hull of D) and the plant perturbations the expert is expected to ride
out: constant and gusty wind, model mismatch, sensor noise, a weak actuator, actuator lag and
measurement delay. The perturbation is applied in the simulator only; the controller never sees
it (it gets measured states and its commands are altered downstream).

:func:`draw` turns a scenario and a split (``val`` or ``test``, each with its own seed) into a
:class:`Case`: concrete starts and a :class:`Realization` of every random quantity, drawn once,
so that every controller (surrogate, MPC, LQR, zero) meets exactly the same episodes.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, fields

import numpy as np

from pimpcs.systems.base import System, check_length
from pimpcs.util.schema import setting, validate

SPLITS = ("val", "test")


@dataclass(frozen=True)
class Scenario:
    """One scenario of the benchmark; every magnitude is a config value (``conf/scenario``).

    Ranges ``(lo, hi)`` are drawn uniformly per episode. ``outside_hull`` keeps only starts
    outside the convex hull of the states of D (the paper's definition of out of distribution),
    checked by linear programming, not by a box. Sizes follow the system (:meth:`check`):
    ``low``/``high`` and ``noise_std`` have one entry per state (``low``/``high`` null: the
    system's start box, or its OOD box with ``outside_hull``), ``wind`` one per disturbance
    axis, ``param_scale`` names parameters the system lists as ``mismatch_params``.
    """

    name: str = "nominal"
    low: tuple[float, ...] | None = None
    high: tuple[float, ...] | None = None
    outside_hull: bool = False
    seed: int = setting(0, ge=0)
    wind: tuple[float, ...] = ()  # constant external force per disturbance axis; () = none
    gust_std: float = setting(0.0, ge=0)  # stationary std of an OU gust on each axis
    gust_tau: float = setting(0.5, gt=0)  # s, gust correlation time
    # plant parameter / nominal parameter, drawn per episode: {name: [lo, hi]}
    param_scale: dict[str, tuple[float, float]] = field(default_factory=dict)
    noise_std: tuple[float, ...] = ()  # measurement noise std per state component; () = none
    # fraction of effectiveness lost on one input (which one drawn per episode)
    input_loss: float = setting(0.0, ge=0, lt=1)
    lag_tau: float = setting(0.0, ge=0)  # s, first-order actuator lag; 0 = none
    delay: int = setting(0, ge=0)  # control periods between measurement and action

    def __post_init__(self) -> None:
        k = f"scenario.{self.name}"
        validate(self, k)
        if self.low is not None and self.high is not None:
            if len(self.low) != len(self.high):
                raise ValueError(f"{k}.low and {k}.high must have the same length")
            if any(lo > hi for lo, hi in zip(self.low, self.high)):
                raise ValueError(f"{k}.low={list(self.low)} exceeds {k}.high={list(self.high)}")
        if any(v < 0 for v in self.noise_std):
            raise ValueError(f"{k}.noise_std={list(self.noise_std)} must be >= 0")
        for name, r in self.param_scale.items():
            if len(r) != 2 or not 0 < r[0] <= r[1]:
                raise ValueError(f"{k}.param_scale.{name}={list(r)} must be a range 0 < lo <= hi")
        object.__setattr__(
            self, "param_scale", {n: tuple(map(float, r)) for n, r in self.param_scale.items()}
        )

    def box(self, system: System) -> tuple[np.ndarray, np.ndarray]:
        """The initial-state box: the scenario's own, or the system's default."""
        lo, hi = system.ood_box if self.outside_hull else system.start_box
        return (
            np.array(self.low if self.low is not None else lo, float),
            np.array(self.high if self.high is not None else hi, float),
        )

    def check(self, system: System) -> Scenario:
        """Raise a ``ValueError`` naming the key if a size does not fit ``system``."""
        k = f"scenario.{self.name}"
        what = f"one per state of {system.name}: {list(system.state_names)}"
        check_length(f"{k}.low", self.low, system.nx, what)
        check_length(f"{k}.high", self.high, system.nx, what)
        if self.noise_std:
            check_length(f"{k}.noise_std", self.noise_std, system.nx, what)
        if self.wind:
            check_length(
                f"{k}.wind",
                self.wind,
                system.nw,
                f"one per disturbance axis of {system.name}: {list(system.disturbance_names)}",
            )
        if self.gust_std > 0 and not system.nw:
            raise ValueError(f"{k}.gust_std={self.gust_std}: {system.name} has no disturbance axes")
        bad = sorted(set(self.param_scale) - set(system.mismatch_params))
        if bad:
            raise ValueError(
                f"{k}.param_scale names {bad}; {system.name} can scale "
                f"{list(system.mismatch_params)}"
            )
        return self


PER_SEED_TAG = 7919  # the last seed word of a per_seed split's draws (see draw)


@dataclass(frozen=True)
class SplitSettings:
    """How many episodes a split draws per scenario, and the seed that makes it its own."""

    n: int = setting(100, ge=1)
    seed: int = setting(0, ge=0)
    # each training seed draws its own episodes (seeded by scenario, split and training seed),
    # so a claim holds for new episodes; false: every seed meets the same ones (paired)
    per_seed: bool = False
    key: str = "eval.split"  # the config key the messages name

    def __post_init__(self) -> None:
        validate(self, self.key)


@dataclass
class Realization:
    """Every random quantity of a batch of episodes, drawn before any controller runs.

    ``scale`` (n, k): the system's ``mismatch_params`` over nominal; ``eff`` (n, nu):
    effectiveness of each input; ``wind`` (n, T, nw): external force per control period;
    ``noise`` (n, T, nx): measurement noise; ``delay`` (n,): periods of measurement delay;
    ``lag`` (n,): discrete first-order lag coefficient ``exp(-dt/tau)`` of the actuators.
    """

    scale: np.ndarray
    eff: np.ndarray
    wind: np.ndarray
    noise: np.ndarray
    delay: np.ndarray
    lag: np.ndarray

    def __len__(self) -> int:
        return len(self.scale)

    @property
    def steps(self) -> int:
        return self.wind.shape[1]

    def take(self, idx: np.ndarray | slice) -> Realization:
        return Realization(*(getattr(self, f)[idx] for f in _REAL_FIELDS))

    def digest(self) -> str:
        """sha256 of every array: the cache key of rollouts made under this realization."""
        h = hashlib.sha256()
        for f in _REAL_FIELDS:
            a = np.ascontiguousarray(getattr(self, f))
            h.update(f"{f}{a.shape}{a.dtype}".encode())
            h.update(a.tobytes())
        return h.hexdigest()

    @classmethod
    def concat(cls, parts: list[Realization]) -> Realization:
        return cls(*(np.concatenate([getattr(r, f) for r in parts]) for f in _REAL_FIELDS))

    @classmethod
    def nominal(cls, n: int, steps: int, system: System) -> Realization:
        return cls(
            scale=np.ones((n, len(system.mismatch_params))),
            eff=np.ones((n, system.nu)),
            wind=np.zeros((n, steps, system.nw)),
            noise=np.zeros((n, steps, system.nx)),
            delay=np.zeros(n, dtype=int),
            lag=np.zeros(n),
        )


_REAL_FIELDS = tuple(f.name for f in fields(Realization))


@dataclass
class Case:
    """A scenario drawn for one split: its starts and their realization."""

    scenario: Scenario
    split: str
    s0: np.ndarray
    real: Realization = field(repr=False)

    @property
    def name(self) -> str:
        return self.scenario.name


_PROBES: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _hull_probes(digest: str, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point set (``digest`` its hash; the splits and seeds of a job share D): the LPs'
    starting points, the probe directions (``|w|_inf = 1``) and the points' support along them."""
    if digest in _PROBES:
        return _PROBES[digest]
    if len(_PROBES) >= 4:
        _PROBES.pop(next(iter(_PROBES)))
    d = P.shape[1]
    rng = np.random.default_rng(0)
    dirs = np.vstack([np.eye(d), -np.eye(d), rng.normal(size=(4 * d, d))])
    base = np.unique(np.argmax(dirs @ P.T, axis=1))
    probe = np.vstack([dirs, rng.normal(size=(256, d))])
    probe /= np.abs(probe).max(1, keepdims=True)
    support = np.concatenate([(probe[i : i + 32] @ P.T).max(1) for i in range(0, len(probe), 32)])
    _PROBES[digest] = base, probe, support
    return _PROBES[digest]


HULL_ROUNDS = 200  # constraint-generation rounds before the exact LP over all points


def outside_hull(points: np.ndarray, queries: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Which ``queries`` lie outside the convex hull of ``points`` (bool, exact up to ``tol``).

    ``q`` is outside iff a hyperplane separates it: ``max_{w, b} w.q - b`` subject to
    ``w.p_i <= b`` for every point and ``|w|_inf <= 1`` is positive. Solved by constraint
    generation, because an LP over all ~82,000 points of D costs ~0.6 s per query: solve on a
    few points (the extremes along the axes and random directions), add the points the
    hyperplane violates most, repeat until it violates none (then the restricted optimum is
    the full one). Where it has not converged after ``HULL_ROUNDS`` rounds (queries within
    ``tol`` of the hull's boundary can add a few points per round for long), the LP over all
    points decides. Exact, and a few ms per query; a query beyond the points' support along one
    of a few hundred fixed directions is outside without an LP.
    """
    # scipy.optimize is imported where used: a run's config check (which loads this module)
    # refuses a bad input without it (docs/development.md, Imports)
    from scipy.optimize import linprog

    P = np.ascontiguousarray(points, dtype=float)
    Q = np.asarray(queries, dtype=float)
    d = P.shape[1]
    bounds = [(-1.0, 1.0)] * d + [(None, None)]

    def separation(q: np.ndarray, rows: np.ndarray) -> tuple[float, np.ndarray, float]:
        """The LP on the points ``rows``: the largest margin ``w.q - b`` and its ``w``, ``b``."""
        A = np.hstack([P[rows], -np.ones((len(rows), 1))])  # w.p - b <= 0
        res = linprog(
            -np.append(q, -1.0),  # maximise w.q - b
            A_ub=A,
            b_ub=np.zeros(len(rows)),
            bounds=bounds,
            method="highs",
        )
        if res.status != 0:
            raise RuntimeError(f"hull test LP ended with status {res.status}: {res.message}")
        return -res.fun, res.x[:d], res.x[d]

    base, probe, support = _hull_probes(hashlib.sha1(P).hexdigest(), P)
    # Cheap certificates first: q beyond the support of the points along some direction is
    # outside (exact; most OOD candidates fall here, so few need an LP).
    out = (support + tol < Q @ probe.T).any(1)
    for i in np.flatnonzero(~out):
        q = Q[i]
        active = base
        for _ in range(HULL_ROUNDS):
            margin, w, b = separation(q, active)
            if margin <= tol:  # q inside the hull of a subset, hence of all points
                out[i] = False
                break
            viol = P @ w - b
            # only points not yet in the LP: those in it may violate by HiGHS's own feasibility
            # tolerance (~1e-7 > tol), and re-adding them would never end the rounds
            viol[active] = -np.inf
            worst = (
                np.argpartition(viol, -2 * d)[-2 * d :]
                if len(viol) > 2 * d
                else np.arange(len(viol))
            )
            worst = worst[viol[worst] > tol]
            if len(worst) == 0:  # the hyperplane separates q from every point
                out[i] = True
                break
            active = np.union1d(active, worst)
        else:  # near the hull's boundary the rounds can crawl: the LP over all points decides
            out[i] = separation(q, np.arange(len(P)))[0] > tol
    return out


def _ou(
    rng: np.random.Generator, n: int, steps: int, std: float, a: float, axes: int
) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck samples (n, steps, axes) with correlation ``a`` per period."""
    g = np.empty((n, steps, axes))
    g[:, 0] = rng.normal(0.0, std, (n, axes))
    kick = math.sqrt(1.0 - a * a) * std
    for k in range(1, steps):
        g[:, k] = a * g[:, k - 1] + kick * rng.normal(0.0, 1.0, (n, axes))
    return g


def realize(
    sc: Scenario, n: int, steps: int, dt: float, rng: np.random.Generator, system: System
) -> Realization:
    """Draw the perturbations of ``n`` episodes of ``steps`` periods of ``dt`` seconds."""
    scale = np.stack(
        [rng.uniform(*sc.param_scale.get(p, (1.0, 1.0)), size=n) for p in system.mismatch_params],
        axis=1,
    ).reshape(n, len(system.mismatch_params))
    eff = np.ones((n, system.nu))
    if sc.input_loss > 0:
        eff[np.arange(n), rng.integers(0, system.nu, n)] = 1.0 - sc.input_loss
    wind = np.broadcast_to(np.array(sc.wind or (0.0,) * system.nw), (n, steps, system.nw)).copy()
    if sc.gust_std > 0:
        wind += _ou(rng, n, steps, sc.gust_std, math.exp(-dt / sc.gust_tau), system.nw)
    noise_std = np.array(sc.noise_std or (0.0,) * system.nx)
    noise = rng.normal(0.0, 1.0, (n, steps, system.nx)) * noise_std
    lag = math.exp(-dt / sc.lag_tau) if sc.lag_tau > 0 else 0.0
    return Realization(
        scale=scale,
        eff=eff,
        wind=wind,
        noise=noise,
        delay=np.full(n, sc.delay, dtype=int),
        lag=np.full(n, lag),
    )


def draw_starts(
    sc: Scenario,
    n: int,
    seed: list[int],
    steps: int,
    system: System,
    hull_points: np.ndarray | None = None,
) -> tuple[np.ndarray, Realization]:
    """``n`` starts of ``sc`` and their realization, from ``np.random.default_rng(seed)``.

    Starts are uniform in the scenario's box; with ``outside_hull`` candidates inside the hull
    of ``hull_points`` (the states of D) are rejected until ``n`` remain.
    """
    rng = np.random.default_rng(seed)
    sc.check(system)
    lo, hi = sc.box(system)
    if sc.outside_hull:
        if hull_points is None:
            raise ValueError(f"scenario {sc.name} needs the states of D for its hull test")
        keep: list[np.ndarray] = []
        for _ in range(100):
            cand = rng.uniform(lo, hi, size=(max(2 * n, 16), system.nx))
            keep += list(cand[outside_hull(hull_points, cand)])
            if len(keep) >= n:
                break
        else:
            raise ValueError(
                f"scenario {sc.name}: fewer than {n} of its starts lie outside the hull of D; "
                f"widen scenario.{sc.name}.low/high"
            )
        s0 = np.array(keep[:n])
    else:
        s0 = rng.uniform(lo, hi, size=(n, system.nx))
    return s0, realize(sc, n, steps, system.dt_c, rng, system)


def draw(
    sc: Scenario,
    split: str,
    st: SplitSettings,
    steps: int,
    system: System,
    hull_points: np.ndarray | None = None,
    train_seed: int | None = None,
) -> Case:
    """The episodes of ``sc`` for ``split``: seeded by (scenario seed, split seed) only, or with
    ``st.per_seed`` by (scenario seed, split seed, ``train_seed``, :data:`PER_SEED_TAG`): each
    training seed its own."""
    if split not in SPLITS:
        raise ValueError(f"split={split!r} is not one of {list(SPLITS)}")
    seeds = [sc.seed, st.seed]
    if st.per_seed:
        if train_seed is None:
            raise ValueError(f"{st.key}.per_seed=true: the episodes need the run's training seed")
        # a last word that is not 0: SeedSequence([a, b, 0]) is SeedSequence([a, b]), so
        # training seed 0 would otherwise meet the shared episodes
        seeds += [int(train_seed), PER_SEED_TAG]
    s0, real = draw_starts(sc, st.n, seeds, steps, system, hull_points)
    return Case(sc, split, s0, real)


def draw_splits(
    scenarios: tuple[Scenario, ...],
    splits: dict[str, SplitSettings],
    steps: int,
    system: System,
    hull_points: np.ndarray | None = None,
    train_seed: int | None = None,
) -> dict[str, list[Case]]:
    """Both splits of every scenario (a ``per_seed`` split: ``train_seed``'s own episodes);
    raises if any start of one split appears in another."""
    out = {
        name: [draw(sc, name, st, steps, system, hull_points, train_seed) for sc in scenarios]
        for name, st in splits.items()
    }
    names = list(out)
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            for ca, cb in zip(out[names[a]], out[names[b]]):
                common = (ca.s0[:, None, :] == cb.s0[None, :, :]).all(-1)
                if common.any():
                    raise ValueError(
                        f"scenario {ca.name}: splits {names[a]} and {names[b]} share "
                        f"{int(common.sum())} starts; give the splits different seeds"
                    )
    return out
