"""Expert rollouts and the reference dataset ``D = {(s, u_c, s_plus)}``, generated and cached.

Rollouts are computed in parallel with joblib (one MPC per episode, warm-started along it; a
worker's chunk of episodes simulated side by side) and cached by every setting that produces
them: dynamics, expert, simulation and the initial states themselves. The same cached rollouts
serve as training data (on the grid) and as MPC references for evaluation (on random initial
states).

``python -m pimpcs.data export_dir=DIR`` writes ``DIR/dataset.npz`` and ``DIR/system.json``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
from joblib import delayed

from pimpcs.expert import NMPC, MPCSettings
from pimpcs.expert.mpc import for_workers
from pimpcs.simulation.scenarios import Realization
from pimpcs.simulation.simulate import SimSettings, simulate
from pimpcs.systems.base import System, check_length
from pimpcs.util.cache import ArtifactCache
from pimpcs.util.outputs import atomic_path
from pimpcs.util.parallel import pool
from pimpcs.util.progress import progress
from pimpcs.util.schema import setting, validate

log = logging.getLogger(__name__)
# bump when the generation logic changes, to invalidate old cache entries (3: the expert's NLP
# has the applied input as its variable)
ROLLOUT_FORMAT = 3


MAX_STARTS = 100_000  # D's trajectories: each is a closed-loop MPC landing


@dataclass(frozen=True)
class InitialStateSet:
    """Initial states: a grid or uniform samples in a box (null bounds: the system's start box).

    ``grid``: every component whose ``low`` and ``high`` differ from ``low`` to ``high`` with
    ``spacing`` (the others at ``low``), e.g. the paper's 21 x 13 = 273 starts in two position
    components. ``random``: ``n`` uniform samples in ``[low, high]`` with ``seed``, rejecting those
    inside the box ``[exclude_low, exclude_high]`` when given (out-of-distribution sets).
    """

    kind: str = setting("grid", choices=("grid", "random"))
    low: tuple[float, ...] | None = None
    high: tuple[float, ...] | None = None
    spacing: float = setting(0.25, gt=0)
    n: int = setting(100, ge=1, le=100_000)
    seed: int = setting(0, ge=0, le=2**32 - 1)
    exclude_low: tuple[float, ...] | None = None
    exclude_high: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        validate(self, "start_states")
        lo, hi = self.low, self.high
        if lo is not None and hi is not None and any(a > b for a, b in zip(lo, hi)):
            raise ValueError(f"start_states.low={list(lo)} exceeds start_states.high={list(hi)}")
        if (self.exclude_low is None) != (self.exclude_high is None):
            raise ValueError("start_states.exclude_low and start_states.exclude_high go together")

    def for_system(self, system: System) -> InitialStateSet:
        """Null bounds set to the system's start box; every size checked against ``system``."""
        lo, hi = system.start_box
        out = replace(
            self,
            low=tuple(self.low if self.low is not None else lo),
            high=tuple(self.high if self.high is not None else hi),
        )
        what = f"one per state of {system.name}: {list(system.state_names)}"
        for k in ("low", "high", "exclude_low", "exclude_high"):
            check_length(f"start_states.{k}", getattr(out, k), system.nx, what)
        if out.kind == "grid":  # counted before numpy is asked for the grid
            counts = [
                math.floor((b - a) / out.spacing + 1e-9) + 1
                for a, b in zip(out.low, out.high)
                if b > a
            ]
            n = math.prod(counts)
            if n > MAX_STARTS:
                raise ValueError(
                    f"start_states.spacing={out.spacing} is invalid: the grid over "
                    f"start_states.low..high has {' x '.join(map(str, counts))} = {n:,} starts "
                    f"(one MPC landing each); at most {MAX_STARTS:,}: give a larger spacing"
                )
        return out

    def states(self) -> np.ndarray:
        if self.low is None or self.high is None:
            raise ValueError("start_states.low/high are null: call for_system(system) first")
        lo, hi = np.array(self.low), np.array(self.high)
        nx = len(lo)
        if self.kind == "grid":
            dims = [i for i in range(nx) if hi[i] > lo[i]]
            axes = [np.arange(lo[i], hi[i] + 1e-9, self.spacing) for i in dims]
            grids = np.meshgrid(*axes, indexing="ij")
            s0 = np.tile(lo, (grids[0].size if grids else 1, 1))
            for i, g in zip(dims, grids):
                s0[:, i] = g.ravel()
            return s0
        rng = np.random.default_rng(self.seed)
        out: list[np.ndarray] = []
        while sum(len(o) for o in out) < self.n:
            cand = rng.uniform(lo, hi, size=(max(self.n, 64), nx))
            if self.exclude_low is not None:
                inside = ((cand >= self.exclude_low) & (cand <= self.exclude_high)).all(1)
                cand = cand[~inside]
            out.append(cand)
        return np.concatenate(out)[: self.n]


@dataclass
class ExpertRollouts:
    """Closed-loop MPC trajectories with per-solve statistics.

    ``states`` (n, T+1, nx), ``u_c`` (n, T, nu), ``u`` (n, T, nu) the input the plant got;
    ``solve_ms``, ``solve_ok``, ``iterations``, ``fallback`` are (n, T). A trajectory with any
    failed solve is *flagged*, not dropped.
    """

    s0: np.ndarray
    states: np.ndarray
    u_c: np.ndarray
    u: np.ndarray
    solve_ms: np.ndarray
    solve_ok: np.ndarray
    iterations: np.ndarray
    fallback: np.ndarray

    @property
    def failed_trajectories(self) -> np.ndarray:
        return np.flatnonzero(~self.solve_ok.all(1))

    def save(self, path: Path) -> None:
        np.savez(path / "rollouts.npz", **{f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def load(cls, path: Path) -> ExpertRollouts:
        """Read ``rollouts.npz``; ValueError if its arrays do not fit together (a damaged file)."""
        with np.load(path / "rollouts.npz", allow_pickle=False) as z:
            r = cls(**{f.name: z[f.name] for f in fields(cls)})
        n, T = r.u_c.shape[:2] if r.u_c.ndim == 3 else (-1, -1)
        nx, nu = r.s0.shape[-1], r.u_c.shape[-1]
        want = {"s0": (n, nx), "states": (n, T + 1, nx), "u_c": (n, T, nu), "u": (n, T, nu)}
        want |= {k: (n, T) for k in ("solve_ms", "solve_ok", "iterations", "fallback")}
        bad = {k: getattr(r, k).shape for k, v in want.items() if getattr(r, k).shape != v}
        if n < 0 or bad:
            raise ValueError(f"rollouts.npz arrays do not fit together: u_c {r.u_c.shape}, {bad}")
        return r


class _ChunkExperts:
    """Batch policy of a chunk of episodes: one MPC per row (its own warm start), solved only
    for the rows still flying (``set_active``); with DART the executed correction carries the
    row's Gaussian noise and the clean one is kept as the label. Simulating the chunk's episodes
    side by side shares the plant's per-period cost between them; each row's MPC sees exactly
    the states it would see alone."""

    def __init__(self, system, mpc, library, n, dart) -> None:
        self.experts = [NMPC(system, mpc, library=library) for _ in range(n)]
        self.nu = system.nu
        self.active = np.ones(n, dtype=bool)
        self.clean: list[list[np.ndarray]] = [[] for _ in range(n)]
        self.dart = None
        if dart is not None:
            std, seed, ids = dart
            self.dart = (std, [np.random.default_rng([seed, int(i)]) for i in ids])

    def set_active(self, active: np.ndarray) -> None:
        self.active = np.asarray(active, dtype=bool)

    def __call__(self, y: np.ndarray) -> np.ndarray:
        out = np.zeros((len(y), self.nu))
        for i in np.flatnonzero(self.active):
            u = self.experts[i](y[i : i + 1])
            if self.dart is not None:
                std, rngs = self.dart
                self.clean[i].append(u[0])
                u = u + rngs[i].normal(0.0, std, size=u.shape)
            out[i] = u[0]
        return out


def _rollout_chunk(
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    s0: np.ndarray,
    real: Realization | None = None,
    dart: tuple[tuple[float, float], int, np.ndarray] | None = None,
    library: str | None = None,
) -> tuple[np.ndarray, ...]:
    """Rollouts of a chunk of episodes, one MPC each, simulated side by side; with ``dart =
    (std, seed, episode ids)`` the executed correction carries Gaussian noise (DART) while
    ``u_c`` records the clean one (the label)."""
    policy = _ChunkExperts(system, mpc, library, len(s0), dart)
    r = simulate(policy, s0, system, sim, real)
    outs = []
    for i, expert in enumerate(policy.experts):
        st = expert.stats
        pad = sim.steps - len(st)  # periods after a crash: no solve (see SimSettings)
        clean = policy.clean[i] + [np.zeros(system.nu)] * pad
        u_c = r.u_c[i] if dart is None else np.array(clean)
        outs.append(
            (
                r.states[i],
                u_c.reshape(sim.steps, system.nu),
                r.u[i],
                np.array([x.wall_s * 1e3 for x in st] + [0.0] * pad),
                np.array([x.success for x in st] + [True] * pad),
                np.array([x.iterations for x in st] + [0] * pad),
                np.array([x.fallback_used for x in st] + [False] * pad),
            )
        )
    return tuple(np.stack(a) for a in zip(*outs))


def _indexed_chunk(i: np.ndarray, *args: object) -> tuple[np.ndarray, tuple]:
    return i, _rollout_chunk(*args)  # type: ignore[arg-type]


def generate_rollouts(
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    s0: np.ndarray,
    n_jobs: int = 2,
    chunk: int | None = None,
    desc: str = "expert rollouts",
    real: Realization | None = None,
    dart_std: tuple[float, float] | None = None,
    dart_seed: int = 0,
    cache_root: str | None = None,
) -> ExpertRollouts:
    """MPC closed-loop rollouts from each initial state, in parallel, with progress.

    The expert's generated solver is built (or loaded from the cache under ``cache_root``)
    once here and shared by the workers.

    With ``real`` each episode runs under its perturbations (a scenario); the MPC plans with
    the nominal model on the measured states. With ``dart_std`` (N, per input) the executed
    correction is the expert's plus Gaussian noise and ``u_c`` holds the clean one.
    """
    dart = None if dart_std is None or not any(dart_std) else (tuple(dart_std), dart_seed)
    s0 = np.atleast_2d(np.asarray(s0, dtype=float))
    if chunk is None:  # about 4 chunks per worker, 4-32 episodes side by side in each
        chunk = int(np.clip(np.ceil(len(s0) / (4 * max(1, n_jobs))), 4, 32))
    idx = [np.arange(i, min(i + chunk, len(s0))) for i in range(0, len(s0), chunk)]
    mpc, library = for_workers(system, mpc, cache_root)
    jobs = (
        delayed(_indexed_chunk)(
            i,
            system,
            mpc,
            sim,
            s0[i],
            None if real is None else real.take(i),
            None if dart is None else (*dart, i),
            library,
        )
        for i in idx
    )
    parts: dict[int, tuple] = {}
    # workers die with this process, even on SIGKILL (pimpcs.util.interrupts.worker_init)
    par = pool(n_jobs, return_as="generator_unordered")  # loky processes, or Ray tasks
    with progress(total=len(s0), desc=desc, unit="traj") as bar:
        for i, res in par(jobs):
            parts[int(i[0])] = res
            bar.update(len(i))
    cols = list(zip(*(parts[k] for k in sorted(parts))))
    st, uc, u, ms, ok, it, fb = (np.concatenate(c) for c in cols)
    out = ExpertRollouts(s0, st, uc, u, ms, ok, it, fb)
    if len(out.failed_trajectories):
        log.warning(
            "%d of %d expert trajectories contain failed solves: %s",
            len(out.failed_trajectories),
            len(s0),
            out.failed_trajectories.tolist(),
        )
    return out


def expert_rollouts(
    cache: ArtifactCache,
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    s0: np.ndarray,
    n_jobs: int = 2,
    desc: str = "expert rollouts",
    real: Realization | None = None,
    dart_std: tuple[float, float] | None = None,
    dart_seed: int = 0,
) -> tuple[ExpertRollouts, Path, bool]:
    """Cached :func:`generate_rollouts`; returns ``(rollouts, cache_dir, hit)``."""
    s0 = np.atleast_2d(np.asarray(s0, dtype=float))
    settings = {"format": ROLLOUT_FORMAT, "dynamics": system, "expert": mpc, "sim": sim, "s0": s0}
    if real is not None:
        settings["realization"] = real.digest()
    if dart_std is not None and any(dart_std):
        settings["dart"] = [list(dart_std), dart_seed]
    return cache.get_or_create(
        "rollouts",
        settings,
        lambda: generate_rollouts(
            system,
            mpc,
            sim,
            s0,
            n_jobs=n_jobs,
            desc=desc,
            real=real,
            dart_std=dart_std,
            dart_seed=dart_seed,
            cache_root=str(cache.root),
        ),
        ExpertRollouts.save,
        ExpertRollouts.load,
    )


@dataclass
class Dataset:
    """Tuples ``(s, u_c, s_plus)`` with trajectory index ``traj`` and step index ``k``."""

    s: np.ndarray
    u_c: np.ndarray
    s_plus: np.ndarray
    traj: np.ndarray
    k: np.ndarray

    def __len__(self) -> int:
        return len(self.s)

    @classmethod
    def from_rollouts(cls, r: ExpertRollouts) -> Dataset:
        n, T = r.u_c.shape[:2]
        return cls(
            s=r.states[:, :-1].reshape(-1, r.states.shape[-1]),
            u_c=r.u_c.reshape(-1, r.u_c.shape[-1]),
            s_plus=r.states[:, 1:].reshape(-1, r.states.shape[-1]),
            traj=np.repeat(np.arange(n), T),
            k=np.tile(np.arange(T), n),
        )

    def save_npz(self, path: str | Path) -> None:
        """Write the documented exchange format (arrays s, u_c, s_plus, traj, k)."""
        np.savez(path, s=self.s, u_c=self.u_c, s_plus=self.s_plus, traj=self.traj, k=self.k)

    @classmethod
    def load_npz(cls, path: str | Path) -> Dataset:
        with np.load(path) as z:
            return cls(**{f.name: z[f.name] for f in fields(cls)})


EXPORT_FILES = ("dataset.npz", "system.json")  # what :func:`export` writes


def export(dataset: Dataset, system: System, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``dataset.npz`` and ``system.json`` into ``out_dir``, each through a temporary
    file renamed into place (a crash never leaves half a file)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    npz, sysjson = (out / f for f in EXPORT_FILES)
    with atomic_path(npz) as tmp, open(tmp, "wb") as fh:  # np.savez would add .npz to a name
        dataset.save_npz(fh)
    with atomic_path(sysjson) as tmp:
        system.write_system_json(tmp)
    return npz, sysjson
