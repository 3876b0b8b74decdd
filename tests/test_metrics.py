import numpy as np
import pytest

from pimpcs.simulation.metrics import (
    first_entry_time,
    landing_metrics,
    safes,
    successes,
    tracking_errors,
)
from pimpcs.systems.planar_quadrotor import PlanarQuadrotor

DT = 0.05
SYS = PlanarQuadrotor(dt_c=DT)


def _traj(ys, xs=None):
    ys = np.asarray(ys, float)
    s = np.zeros((len(ys), 6))
    s[:, 1] = ys
    if xs is not None:
        s[:, 0] = xs
    return s


def test_hand_made_trajectories():
    lands = _traj([2.0, 1.0, 0.4, 0.3, 0.2, 0.1])  # enters at k=2 and stays
    dips = _traj([2.0, 1.0, 0.4, -0.1, 0.2, 0.1])  # below ground at k=3, then back
    never = _traj([2.0, 1.9, 1.8, 1.7, 1.6, 1.5])
    states = np.stack([lands, dips, never])
    np.testing.assert_array_equal(successes(states, SYS), [True, True, False])
    np.testing.assert_array_equal(safes(states, SYS), [True, False, True])
    t = first_entry_time(states, DT, SYS)
    assert t[0] == pytest.approx(0.10) and t[1] == pytest.approx(0.10) and np.isnan(t[2])
    m = landing_metrics(states, DT, SYS)
    assert m["success_rate"] == pytest.approx(2 / 3)
    assert m["safe_rate"] == pytest.approx(2 / 3)
    assert m["landing_time"] == pytest.approx(0.10)


def test_leaving_the_region_is_not_a_success():
    bounce = _traj([1.0, 0.3, 0.2, 0.8, 0.9, 1.0])
    drift = _traj([0.3] * 6, xs=[0, 0.2, 0.4, 0.6, 0.7, 0.8])
    states = np.stack([bounce, drift])
    assert not successes(states, SYS).any()
    assert np.isnan(landing_metrics(states, DT, SYS)["landing_time"])


def test_tracking_error_over_successful_runs_only():
    ref = np.stack([_traj([1.0, 0.5, 0.2, 0.1]), _traj([1.0, 0.5, 0.2, 0.1])])
    sur = ref.copy()
    sur[0, :, 0] += 0.3  # constant 0.3 m offset in x, still lands (|x| <= 0.5)
    sur[1, :, 1] += 5.0  # never lands
    np.testing.assert_allclose(tracking_errors(sur, ref, SYS), [0.3, 5.0])
    m = landing_metrics(sur, DT, SYS, reference=ref)
    assert m["success_rate"] == 0.5
    assert m["tracking_error"] == pytest.approx(0.3)


# ---- continuous scenario metrics on hand-made trajectories ---------------------------------


def test_scenario_metrics_on_hand_made_runs():
    from pimpcs.simulation.metrics import episode_cost, scenario_metrics

    dt, T = 0.5, 4
    u_e = np.array([2.0, 2.0])
    # run 0 lands at t = 1.0 and stays; run 1 dips to y = -0.3 and ends at (3, 4)
    s = np.zeros((2, T + 1, 6))
    s[0, :, 1] = [3.0, 1.0, 0.4, 0.3, 0.2]
    s[1, :, 0] = [0, 1, 2, 3, 3]
    s[1, :, 1] = [1.0, -0.3, 2.0, 4.0, 4.0]
    u_c = np.ones((2, T, 2))
    u = np.tile(u_e, (2, T, 1))
    u[1] += [3.0, 4.0]  # run 1 deviates from hover by |(3, 4)| = 5 N at every step
    q, r = (1.0, 2.0, 0, 0, 0, 0), (0.5, 0.5)
    ref_s = s.copy()
    ref_s[1, :, :] = 0.0
    ref_s[1, :, 1] = 1.0
    ref_u = np.zeros((2, T, 2))
    sys = PlanarQuadrotor(m=0.4, g=10.0, dt_c=dt)  # u_e = m g / 2 = 2 N per rotor
    np.testing.assert_array_equal(sys.u_e, u_e)
    m = scenario_metrics(s, u_c, u, sys, q, r, reference=(ref_s, ref_u))
    assert m["success_rate"] == 0.5 and m["safe_rate"] == 0.5
    assert m["landing_time"] == 1.0 and m["landing_time_p50"] == 1.0
    assert np.isclose(m["max_violation"], 0.3)
    assert np.isclose(m["final_error"], (0.2 + 5.0) / 2)
    assert np.isclose(m["control_effort"], (0.0 + 5.0) / 2)
    # costs by hand: run 0 J = 2 (y^2 over k<T) + 4 * 0.5 * 2; its reference is itself but
    # with u_c = 0; run 1 against y = 1 held with u_c = 0
    j0 = 2 * (9 + 1 + 0.16 + 0.09) + 4.0
    j0_ref = 2 * (9 + 1 + 0.16 + 0.09)
    j1 = (0 + 1 + 4 + 9) + 2 * (1 + 0.09 + 4 + 16) + 4.0
    j1_ref = 2 * 4
    np.testing.assert_allclose(episode_cost(s, u_c, q, r), [j0, j1])
    assert np.isclose(m["cost_ratio"], (j0 / j0_ref + j1 / j1_ref) / 2)


def test_v_nondecrease_counts_steps():
    from pimpcs.simulation.metrics import scenario_metrics

    s = np.zeros((1, 5, 6))
    s[0, :, 0] = [4, 3, 3, 1, 2]  # V = x^2 with P = e1 e1': down, equal, down, up
    P = np.zeros((6, 6))
    P[0, 0] = 1
    z = np.zeros((1, 4, 2))
    m = scenario_metrics(s, z, z, PlanarQuadrotor(dt_c=0.1), (1,) * 6, (1, 1), P=P)
    assert m["v_nondecrease"] == 0.5
