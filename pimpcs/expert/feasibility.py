"""Infeasible samples of D and the filters that remove them (the paper's future work).

The paper explains its low safe rates by tuples of D whose successor violates the state
constraints (in the paper, ``y < 0``): L2 then teaches the network to reproduce a crash
and L3 to call it a decrease. An expert without the constraints and with an aggressive cost
produces them (``expert=paper``). Each filter keeps trajectory indices meaningful: a kept
tuple ``(traj, k)`` is still step ``k`` of rollout ``traj``, and ``s_plus`` of step ``k`` is
``s`` of step ``k + 1``
wherever both are kept.

* ``drop``: remove every tuple whose successor is infeasible (from every loss term).
* ``project``: project every state of the trajectory onto the constraint box (successor and
  next state alike, so the trajectory stays continuous); labels unchanged.
* ``resolve``: from the first infeasible successor on, re-solve with the constraint on: the
  rest of that trajectory is the constrained expert's closed loop from that state. Whatever
  the constrained expert still leaves infeasible is dropped.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from pimpcs.expert import MPCSettings
from pimpcs.expert.data import Dataset, ExpertRollouts, expert_rollouts
from pimpcs.simulation.simulate import SimSettings
from pimpcs.systems.base import System, project, satisfied
from pimpcs.util.cache import ArtifactCache

log = logging.getLogger(__name__)


def infeasible_successors(r: ExpertRollouts, system: System) -> np.ndarray:
    """(n, T) True where step k's successor (state k + 1) violates a state constraint."""
    return ~satisfied(r.states[:, 1:], system)


def _drop(d: Dataset, system: System) -> Dataset:
    keep = satisfied(d.s_plus, system)
    return Dataset(d.s[keep], d.u_c[keep], d.s_plus[keep], d.traj[keep], d.k[keep])


def _resolve(
    r: ExpertRollouts,
    cache: ArtifactCache,
    system: System,
    mpc: MPCSettings,
    sim: SimSettings,
    n_jobs: int,
) -> ExpertRollouts:
    """Each trajectory with an infeasible successor continued by the constrained expert."""
    bad = infeasible_successors(r, system)
    rows = np.flatnonzero(bad.any(1))
    if not len(rows):
        return r
    first = bad[rows].argmax(1)  # step whose successor is the first infeasible state
    mpc_c = replace(mpc, state_constraints=True)
    st, uc, u = r.states.copy(), r.u_c.copy(), r.u.copy()
    ok = r.solve_ok.copy()
    T = r.u_c.shape[1]
    for steps in np.unique(T - first):  # one batched, cached rollout per remaining length
        sel = rows[(T - first) == steps]
        k0 = T - steps
        re, _, _ = expert_rollouts(
            cache, system, mpc_c, replace(sim, steps=int(steps)), r.states[sel, k0], n_jobs,
            desc=f"re-solve from step {k0}",
        )  # fmt: skip
        st[sel, k0:], uc[sel, k0:], u[sel, k0:] = re.states, re.u_c, re.u
        ok[sel, k0:] = re.solve_ok
    return replace(r, states=st, u_c=uc, u=u, solve_ok=ok)


def filter_dataset(
    r: ExpertRollouts,
    mode: str,
    system: System,
    cache: ArtifactCache | None = None,
    mpc: MPCSettings | None = None,
    sim: SimSettings | None = None,
    n_jobs: int = 2,
) -> tuple[Dataset, dict[str, float]]:
    """D from the expert's rollouts with the infeasible successors handled by ``mode``.

    Returns D and a report: infeasible successors and affected trajectories before, tuples
    removed, infeasible successors left (0 for every mode but ``none``).
    """
    bad = infeasible_successors(r, system)
    report = {
        "infeasible_successors": float(bad.sum()),
        "infeasible_trajectories": float(bad.any(1).sum()),
    }
    if mode == "none":
        d = Dataset.from_rollouts(r)
    elif mode == "drop":
        d = _drop(Dataset.from_rollouts(r), system)
    elif mode == "project":
        d = Dataset.from_rollouts(replace(r, states=project(r.states, system)))
    elif mode == "resolve":
        if cache is None or mpc is None or sim is None:
            raise ValueError("filter 'resolve' needs the cache, expert and simulation")
        d = _drop(Dataset.from_rollouts(_resolve(r, cache, system, mpc, sim, n_jobs)), system)
    else:
        raise ValueError(f"data.filter={mode!r} is not one of none, drop, project, resolve")
    n_all = r.u_c.shape[0] * r.u_c.shape[1]
    report["removed_tuples"] = float(n_all - len(d))
    report["infeasible_left"] = float((~satisfied(d.s_plus, system)).sum())
    if report["infeasible_successors"]:
        log.info(
            "D: %d tuples in %d trajectories have a successor outside the constraints; filter %s "
            "removed %d tuples, %d infeasible successors left",
            report["infeasible_successors"],
            report["infeasible_trajectories"],
            mode,
            report["removed_tuples"],
            report["infeasible_left"],
        )
    return d, report
