import numpy as np
import pytest

from pimpcs.metrics import first_entry_time, landing_metrics, safes, successes, tracking_errors

DT = 0.05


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
    np.testing.assert_array_equal(successes(states), [True, True, False])
    np.testing.assert_array_equal(safes(states), [True, False, True])
    t = first_entry_time(states, DT)
    assert t[0] == pytest.approx(0.10) and t[1] == pytest.approx(0.10) and np.isnan(t[2])
    m = landing_metrics(states, DT)
    assert m["success_rate"] == pytest.approx(2 / 3)
    assert m["safe_rate"] == pytest.approx(2 / 3)
    assert m["landing_time"] == pytest.approx(0.10)


def test_leaving_the_region_is_not_a_success():
    bounce = _traj([1.0, 0.3, 0.2, 0.8, 0.9, 1.0])
    drift = _traj([0.3] * 6, xs=[0, 0.2, 0.4, 0.6, 0.7, 0.8])
    states = np.stack([bounce, drift])
    assert not successes(states).any()
    assert np.isnan(landing_metrics(states, DT)["landing_time"])


def test_tracking_error_over_successful_runs_only():
    ref = np.stack([_traj([1.0, 0.5, 0.2, 0.1]), _traj([1.0, 0.5, 0.2, 0.1])])
    sur = ref.copy()
    sur[0, :, 0] += 0.3  # constant 0.3 m offset in x, still lands (|x| <= 0.5)
    sur[1, :, 1] += 5.0  # never lands
    np.testing.assert_allclose(tracking_errors(sur, ref), [0.3, 5.0])
    m = landing_metrics(sur, DT, reference=ref)
    assert m["success_rate"] == 0.5
    assert m["tracking_error"] == pytest.approx(0.3)
