import numpy as np
import pytest

from pimpcs.expert import NMPC, MPCSettings
from pimpcs.expert.data import InitialStateSet, generate_rollouts
from pimpcs.simulation.metrics import safes, successes
from pimpcs.simulation.simulate import SimSettings

CORNERS_AND_CENTRE = np.array([[-2.5, 3.5], [-2.5, 6.5], [2.5, 3.5], [2.5, 6.5], [0.0, 5.0]])


def _starts(xy):
    s0 = np.zeros((len(xy), 6))
    s0[:, :2] = xy
    return s0


def test_mpc_lands_from_corners_and_centre(params):
    r = generate_rollouts(params, MPCSettings(), SimSettings(), _starts(CORNERS_AND_CENTRE), 2)
    assert successes(r.states, params).all(), r.states[:, -1, :2]
    assert safes(r.states, params).all()
    assert r.solve_ok.all()
    assert np.all(r.iterations >= 1)
    assert np.all(r.solve_ms > 0)


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_other_solvers_agree_with_default(params, solver):
    s0 = np.array([1.0, 5.0, 0, 0, 0, 0])
    a, b = NMPC(params, MPCSettings()), NMPC(params, MPCSettings(solver=solver, fallback=None))
    ua, sa = a.solve(s0)
    ub, sb = b.solve(s0)
    assert sa.success and sb.success and sb.solver == solver
    np.testing.assert_allclose(ua, ub, atol=1e-4)


def test_failed_solve_is_flagged_not_hidden(params):
    # One SQP iteration cannot converge from a cold start far from hover: the stats must say
    # so, and without a fallback the failure must be visible.
    mpc = NMPC(params, MPCSettings(max_iter=1, fallback=None))
    _, st = mpc.solve(np.array([2.5, 6.5, 0.5, 2.0, -2.0, 1.0]))
    assert not st.success
    assert st.status != "Solve_Succeeded"
    mpc2 = NMPC(params, MPCSettings(max_iter=1, fallback="ipopt"))
    _, st2 = mpc2.solve(np.array([2.5, 6.5, 0.5, 2.0, -2.0, 1.0]))
    assert st2.fallback_used and st2.success and st2.solver == "ipopt"


def test_bad_solver_name_lists_choices():
    with pytest.raises(ValueError, match="sqpmethod"):
        MPCSettings(solver="snopt")


def test_grid_is_papers(params):
    s0 = InitialStateSet().for_system(params).states()
    assert s0.shape == (273, 6)
    assert np.isclose(s0[:, 0].min(), -2.5) and np.isclose(s0[:, 1].max(), 6.5)
    np.testing.assert_array_equal(s0[:, 2:], 0)
