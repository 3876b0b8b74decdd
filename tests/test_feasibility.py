"""Filters of infeasible successors: every one removed, trajectory indices still meaningful."""

import numpy as np
import pytest

from pimpcs.expert import MPCSettings
from pimpcs.expert.data import ExpertRollouts, expert_rollouts
from pimpcs.expert.feasibility import filter_dataset, infeasible_successors
from pimpcs.simulation.simulate import SimSettings
from pimpcs.systems.planar_quadrotor import PlanarQuadrotor
from pimpcs.util.cache import ArtifactCache

QUAD = PlanarQuadrotor()


def _rollouts(states: np.ndarray) -> ExpertRollouts:
    n, T1, _ = states.shape
    T = T1 - 1
    z = np.zeros((n, T))
    uc = np.arange(n * T * 2, dtype=float).reshape(n, T, 2)  # labels we can trace
    return ExpertRollouts(states[:, 0], states, uc, uc + 1.0, z, z == 0, z.astype(int), z != 0)


def _hand_made():
    """Three trajectories of 10 steps; the first dips below the ground at samples 4-6."""
    T = 10
    st = np.zeros((3, T + 1, 6))
    st[..., 0] = np.arange(3)[:, None]
    st[0, :, 1] = [3, 2, 1, 0.5, -0.1, -0.05, -0.01, 0.0, 0.02, 0.02, 0.02]
    st[1, :, 1] = np.linspace(2.0, 0.1, T + 1)
    st[2, :, 1] = [1, 0.5, 0.1, -0.2, 0.1, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]
    st[..., 4] = np.gradient(st[..., 1], axis=1)
    return _rollouts(st)


def _check_indices(r: ExpertRollouts, d, states: np.ndarray) -> None:
    """(traj, k) of every kept tuple is step k of rollout traj, with its label."""
    np.testing.assert_array_equal(d.s, states[d.traj, d.k])
    np.testing.assert_array_equal(d.u_c, r.u_c[d.traj, d.k])
    np.testing.assert_array_equal(d.s_plus, states[d.traj, d.k + 1])


def test_none_keeps_and_counts_the_infeasible_successors():
    r = _hand_made()
    d, rep = filter_dataset(r, "none", QUAD)
    assert rep["infeasible_successors"] == 4 and rep["infeasible_trajectories"] == 2
    assert rep["infeasible_left"] == 4 and len(d) == 30


def test_drop_removes_exactly_the_infeasible_successors():
    r = _hand_made()
    d, rep = filter_dataset(r, "drop", QUAD)
    assert (d.s_plus[:, 1] >= 0).all() and rep["infeasible_left"] == 0
    removed = {(0, 3), (0, 4), (0, 5), (2, 2)}  # the steps whose successor is below ground
    kept = set(zip(d.traj.tolist(), d.k.tolist()))
    assert kept == {(i, k) for i in range(3) for k in range(10)} - removed
    _check_indices(r, d, r.states)


def test_project_keeps_every_trajectory_continuous():
    r = _hand_made()
    d, rep = filter_dataset(r, "project", QUAD)
    assert len(d) == 30 and rep["infeasible_left"] == 0 and (d.s[:, 1] >= 0).all()
    same = d.traj[1:] == d.traj[:-1]
    np.testing.assert_array_equal(d.s[1:][same], d.s_plus[:-1][same])  # continuous
    proj = r.states.copy()
    proj[..., 1] = np.maximum(proj[..., 1], 0)
    _check_indices(r, d, proj)
    assert d.s_plus[(d.traj == 0) & (d.k == 3)][0, 1] == 0.0  # -0.1 projected onto y = 0


def test_resolve_continues_with_the_constrained_expert(params, tmp_path):
    """A real aggressive expert without the constraint, then the filter re-solves."""
    cache = ArtifactCache(tmp_path)
    sim = SimSettings(steps=30)
    # CasADi's interpreter: no solver compiled into the fresh cache for each expert
    paper = MPCSettings(
        q=(1, 20, 10, 1, 0.5, 0.5), r=(0.5, 0.5), state_constraints=False, backend="interpreted"
    )
    s0 = np.array([[0.0, 0.6, 0.0, 0.0, -2.0, 0.0], [0.5, 6.0, 0.0, 0.0, 0.0, 0.0]])
    r, _, _ = expert_rollouts(cache, params, paper, sim, s0, 1)
    bad = infeasible_successors(r, params)
    assert bad[0].any() and not bad[1].any()  # the fast low start overshoots below ground
    k0 = int(bad[0].argmax())
    d, rep = filter_dataset(r, "resolve", params, cache, paper, sim, 1)
    assert rep["infeasible_left"] == 0 and (d.s_plus[:, 1] >= 0).all()
    t0 = d.traj == 0
    # before the first infeasible successor: the original tuples, untouched
    early = t0 & (d.k < k0)
    np.testing.assert_array_equal(d.s[early], r.states[0, :k0])
    # from there: the constrained expert's closed loop from the same state
    c, _, _ = expert_rollouts(
        cache, params, MPCSettings(q=paper.q, r=paper.r, backend="interpreted"),
        SimSettings(steps=30 - k0),
        r.states[0, k0][None], 1,
    )  # fmt: skip
    late = t0 & (d.k >= k0)
    np.testing.assert_allclose(d.s[late], c.states[0, :-1][d.k[late] - k0])
    np.testing.assert_allclose(d.u_c[late], c.u_c[0][d.k[late] - k0])
    # the untouched trajectory is whole
    np.testing.assert_array_equal(d.s[d.traj == 1], r.states[1, :-1])


def test_unknown_filter_lists_the_choices():
    with pytest.raises(ValueError, match="none, drop, project, resolve"):
        filter_dataset(_hand_made(), "clip", QUAD)
