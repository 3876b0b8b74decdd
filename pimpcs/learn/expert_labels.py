"""Expert labels on visited states: the MPC's first correction at every state of a rollout,
warm-started along it (:func:`label_states`, :func:`label_rollouts`), as :class:`Labelled`
tuples with the nominal model's successor, and those tuples as D's (:func:`to_dataset`).
:mod:`pimpcs.learn.aggregate` labels the learner's DAgger rollouts and the perturbed expert
rollouts with them."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from joblib import delayed

from pimpcs.expert import NMPC, MPCSettings
from pimpcs.expert.data import Dataset
from pimpcs.expert.mpc import for_workers
from pimpcs.simulation.simulate import SimSettings, plant_step
from pimpcs.systems.base import System, satisfied
from pimpcs.util.parallel import pool
from pimpcs.util.progress import progress


@dataclass
class Labelled:
    """Expert-labelled tuples added to D, with where they came from and what they cost."""

    s: np.ndarray  # (n, nx) visited states
    u_c: np.ndarray  # (n, nu) the expert's first correction there
    s_plus: np.ndarray  # (n, nx) nominal successor under it
    episode: np.ndarray  # (n,) which rollout of the round
    k: np.ndarray  # (n,) step index in that rollout
    stats: dict[str, float]

    def save(self, path: Path) -> None:
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "stats"}
        np.savez(path / "labelled.npz", **arrays)
        (path / "stats.json").write_text(json.dumps(self.stats))

    @classmethod
    def load(cls, path: Path) -> Labelled:
        with np.load(path / "labelled.npz", allow_pickle=False) as z:
            arrays = {f.name: z[f.name] for f in fields(cls) if f.name != "stats"}
        out = cls(**arrays, stats=json.loads((path / "stats.json").read_text()))
        n = len(out.s)
        nx = out.s.shape[-1] if out.s.ndim == 2 else -1
        if out.s.ndim != 2 or out.u_c.shape[0] != n or out.s_plus.shape != (n, nx):
            raise ValueError(f"labelled.npz arrays do not fit together: {out.s.shape}")
        return out


def _label_chunk(
    system: System, mpc: MPCSettings, seqs: list[np.ndarray], library: str | None = None
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Expert corrections along each state sequence, warm-started along it (one MPC)."""
    expert = NMPC(system, mpc, library=library)
    out = []
    for seq in seqs:
        expert.reset()
        u = np.empty((len(seq), system.nu))
        ok = np.empty(len(seq), dtype=bool)
        ms = np.empty(len(seq))
        for i, s in enumerate(seq):
            u[i], st = expert.solve(s)
            ok[i], ms[i] = st.success, st.wall_s * 1e3
        out.append((u, ok, ms))
    return out


def label_states(
    system: System,
    mpc: MPCSettings,
    seqs: list[np.ndarray],
    n_jobs: int = 2,
    desc: str = "expert labels",
    cache_root: str | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """The MPC's first correction at every state of each sequence ``(m_i, 6)``.

    Consecutive states of a sequence are close (a rollout), so each solve is warm-started from
    the previous one's shifted plan, as in closed loop; sequences run in parallel (joblib).
    Returns per sequence ``(u_c (m_i, 2), ok (m_i,), solve_ms (m_i,))``. The generated solver
    comes from the cache under ``cache_root`` (see :func:`pimpcs.expert.mpc.for_workers`).
    """
    mpc, library = for_workers(system, mpc, cache_root)
    chunk = max(1, min(8, len(seqs) // max(1, 2 * n_jobs)))
    groups = [list(range(i, min(i + chunk, len(seqs)))) for i in range(0, len(seqs), chunk)]
    par = pool(n_jobs, return_as="generator")  # loky processes, or Ray tasks
    res: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    total = sum(len(s) for s in seqs)
    with progress(total=total, desc=desc, unit="solve") as bar:
        jobs = (delayed(_label_chunk)(system, mpc, [seqs[i] for i in g], library) for g in groups)
        for part, g in zip(par(jobs), groups):
            res += part
            bar.update(sum(len(seqs[i]) for i in g))
    return [r[0] for r in res], [r[1] for r in res], [r[2] for r in res]


def before_failure(states: np.ndarray, system: System) -> np.ndarray:
    """(B, T+1) samples before the first one outside the constraint box or with control lost.

    Those are the states worth an expert label: outside the box the expert's problem (the box
    on its predictions) is infeasible, every solve fails after the fallback's full time
    budget, and the episode has failed anyway.
    """
    bad = ~satisfied(states, system) | system.lost(states)
    return ~np.logical_or.accumulate(bad, axis=1)


def label_rollouts(
    states: np.ndarray,
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    stride: int,
    budget: int | None,
    n_jobs: int,
    desc: str,
    cache_root: str | None = None,
) -> Labelled:
    """Expert labels on the visited states of rollouts ``(B, T+1, nx)`` (every ``stride``-th
    period before a crash or flip, at most ``budget`` in all)."""
    t0 = time.perf_counter()
    alive = before_failure(states[:, :-1], system)
    seqs, idx = [], []
    left = np.inf if budget is None else budget
    for e in range(len(states)):
        ks = np.flatnonzero(alive[e])[::stride]
        ks = ks[: int(min(len(ks), left))]
        if len(ks) == 0:
            continue
        seqs.append(states[e, ks])
        idx.append((e, ks))
        left -= len(ks)
    if not seqs:
        z = np.empty(0, dtype=int)
        stats = {"expert_queries": 0.0, "failed_solves": 0.0, "solve_s_total": 0.0}
        nx, nu = system.nx, system.nu
        return Labelled(np.empty((0, nx)), np.empty((0, nu)), np.empty((0, nx)), z, z, stats)
    labels, oks, ms = label_states(system, mpc, seqs, n_jobs, desc, cache_root)
    s, u, ok, ms_all = (np.concatenate(a) for a in (seqs, labels, oks, ms))
    ep = np.concatenate([np.full(len(ks), e) for e, ks in idx])
    kk = np.concatenate([ks for _, ks in idx])
    sp = plant_step(s, u, system, sim.substeps)[0]
    stats = {
        "expert_queries": float(len(s)),
        "failed_solves": float((~ok).sum()),
        "solve_ms_median": float(np.median(ms_all)),
        "solve_s_total": float(ms_all.sum() / 1e3),
        "wall_s": time.perf_counter() - t0,
    }
    # a failed solve is no label
    return Labelled(s[ok], u[ok], sp[ok], ep[ok].astype(int), kk[ok].astype(int), stats)


def to_dataset(parts: list[Labelled], first_traj: int) -> Dataset:
    """Labelled tuples as D-shaped tuples; each rollout its own trajectory index."""
    s, u, sp, tr, kk = [], [], [], [], []
    nxt = first_traj
    for part in parts:
        if not len(part.s):
            continue
        _, inv = np.unique(part.episode, return_inverse=True)
        s.append(part.s)
        u.append(part.u_c)
        sp.append(part.s_plus)
        tr.append(nxt + inv)
        kk.append(part.k)
        nxt += int(inv.max()) + 1
    if not s:
        return Dataset(
            *(np.empty((0, a.shape[1])) for a in (parts[0].s, parts[0].u_c, parts[0].s_plus)),
            np.empty(0, int),
            np.empty(0, int),
        )
    return Dataset(*(np.concatenate(a) for a in (s, u, sp, tr, kk)))


def concat(a: Dataset, b: Dataset) -> Dataset:
    return Dataset(*(np.concatenate([getattr(a, f.name), getattr(b, f.name)]) for f in fields(a)))
