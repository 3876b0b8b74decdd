"""Each scenario's effect on the plant against closed forms, the hull test, the splits."""

import math

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import Delaunay

from pimpcs.simulation.scenarios import (
    Realization,
    Scenario,
    SplitSettings,
    draw,
    draw_splits,
    outside_hull,
    realize,
)
from pimpcs.simulation.simulate import SimSettings, simulate


def _hold_hover(p):
    """A correction that cancels the stabilizer: the rotors get exactly u_e (open loop)."""
    return lambda y: -(y @ p.K.T)


def _one(sc: Scenario, p, steps: int, n: int = 1, seed: int = 0) -> Realization:
    return realize(sc, n, steps, p.dt_c, np.random.default_rng(seed), p)


def test_constant_wind_pushes_a_hovering_drone_downwind_by_f_over_2m_t2(params):
    p, F, T = params, 0.5, 40
    real = _one(Scenario(name="wind", wind=(F, 0.0)), p, T)
    s0 = np.array([[0.0, 5.0, 0, 0, 0, 0]])
    r = simulate(_hold_hover(p), s0, p, SimSettings(steps=T), real)
    t = r.t
    np.testing.assert_allclose(r.states[0, :, 0], F / (2 * p.m) * t**2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(r.states[0, :, 1], 5.0, atol=1e-9)  # hover thrust holds height
    # the nominal plant with the same open loop does not move
    r0 = simulate(_hold_hover(p), s0, p, SimSettings(steps=T), Realization.nominal(1, T, p))
    np.testing.assert_allclose(r0.states[0, :, :2], [[0.0, 5.0]] * (T + 1), atol=1e-12)


@pytest.mark.parametrize("scale", [0.9, 1.1])
def test_mass_mismatch_changes_the_hover_thrust_needed(params, scale):
    # nominal hover thrust on a plant of mass scale*m: ydd = g/scale - g, constant
    p, T = params, 30
    sc = Scenario(name="m", param_scale={"m": (scale, scale)})
    r = simulate(_hold_hover(p), [[0, 5.0, 0, 0, 0, 0]], p, SimSettings(steps=T), _one(sc, p, T))
    a = p.g / scale - p.g
    np.testing.assert_allclose(r.states[0, :, 1], 5.0 + 0.5 * a * r.t**2, rtol=1e-9)

    # the hover thrust of the heavier plant is scale * u_e: with it, the height holds
    def hold(y):
        return (scale - 1.0) * p.u_e - y @ p.K.T

    r2 = simulate(hold, [[0, 5.0, 0, 0, 0, 0]], p, SimSettings(steps=T), _one(sc, p, T))
    np.testing.assert_allclose(r2.states[0, :, 1], 5.0, atol=1e-9)


def test_inertia_and_arm_mismatch_scale_the_angular_acceleration(params):
    p, T, d = params, 4, 0.05  # a small differential thrust dN on top of hover
    sc = Scenario(name="m", param_scale={"J": (1.25, 1.25), "L": (0.8, 0.8)})

    def diff(y):
        return np.array([[d, -d]]) - y @ p.K.T

    r = simulate(diff, [[0, 5.0, 0, 0, 0, 0]], p, SimSettings(steps=T), _one(sc, p, T))
    alpha = (0.8 * p.L) * 2 * d / (1.25 * p.J)
    np.testing.assert_allclose(r.states[0, :, 5], alpha * r.t, rtol=1e-9)


def test_sensor_noise_is_what_the_controller_sees_not_the_plant(params):
    p, T = params, 20
    sc = Scenario(name="n", noise_std=(0.1, 0.2, 0.01, 0.3, 0.3, 0.1))
    real = _one(sc, p, T, n=3)
    seen = []

    def rec(y):
        seen.append(y.copy())
        return np.zeros((len(y), 2))

    s0 = np.tile([0.0, 5.0, 0, 0, 0, 0], (3, 1))
    r = simulate(rec, s0, p, SimSettings(steps=T), real)
    seen = np.stack(seen, 1)
    np.testing.assert_allclose(seen - r.states[:, :-1], real.noise[:, :T], atol=1e-12)
    assert np.all(np.abs(real.noise.std((0, 1)) / np.array(sc.noise_std) - 1) < 0.35)


def test_one_period_delay_shows_the_previous_state(params):
    p, T = params, 15
    seen = []

    def rec(y):
        seen.append(y.copy())
        return np.full((len(y), 2), 0.3)  # climb, so consecutive states differ

    sc = Scenario(name="d", delay=1)
    r = simulate(rec, [[0.0, 5.0, 0.1, 0, 0, 0]], p, SimSettings(steps=T), _one(sc, p, T))
    seen = np.stack(seen, 1)[0]
    np.testing.assert_array_equal(seen[0], r.states[0, 0])  # nothing older exists yet
    np.testing.assert_array_equal(seen[1:], r.states[0, : T - 1])


def test_first_order_lag_and_rotor_loss_shape_the_applied_thrust(params):
    p, T, tau, loss = params, 4, 0.1, 0.2  # short: the imbalance flips it after ~5 periods
    sc = Scenario(name="a", lag_tau=tau, input_loss=loss)
    real = _one(sc, p, T, n=4, seed=3)
    step = np.array([1.0, 0.5])

    def cmd(y):
        return step - y @ p.K.T  # commanded thrust u_e + step, exactly (no saturation)

    r = simulate(cmd, np.tile([0.0, 5.0, 0, 0, 0, 0], (4, 1)), p, SimSettings(steps=T), real)
    a = math.exp(-p.dt_c / tau)
    k = np.arange(T)[:, None]
    lagged = p.u_e + step * (1 - a ** (k + 1))  # u_k = a u_{k-1} + (1-a) u_cmd, u_{-1} = u_e
    for i in range(4):
        weak = int(np.argmin(real.eff[i]))
        assert sorted(real.eff[i]) == [1 - loss, 1.0]
        np.testing.assert_allclose(r.u[i], lagged * real.eff[i], rtol=1e-12)
        assert np.all(r.u[i, :, weak] < r.u[i, :, 1 - weak])
    assert set(np.argmin(real.eff, 1)) <= {0, 1}


def test_gust_has_its_std_and_correlation_time(params):
    sc = Scenario(name="g", wind=(0.2, 0.0), gust_std=0.4, gust_tau=0.5)
    real = realize(sc, 400, 300, 0.05, np.random.default_rng(1), params)
    g = real.wind - np.array([0.2, 0.0])
    assert abs(g.std() - 0.4) < 0.02
    rho = np.mean(g[:, 1:] * g[:, :-1]) / g.var()
    assert abs(rho - math.exp(-0.05 / 0.5)) < 0.01


def test_perturbed_plant_equals_the_nominal_one_without_perturbation(params):
    p, T = params, 50
    rng = np.random.default_rng(0)
    s0 = np.column_stack([rng.uniform(-2, 2, 5), rng.uniform(3, 6, 5), np.zeros((5, 4))])

    def pol(y):  # pull towards x = 0, y = 4 gently: stays airborne
        return np.column_stack([-0.2 * (y[:, 1] - 4) + 0.05 * y[:, 0]] * 2) * [1, 0.9]

    a = simulate(pol, s0, p, SimSettings(steps=T))
    b = simulate(pol, s0, p, SimSettings(steps=T), Realization.nominal(5, T, p))
    np.testing.assert_allclose(a.states, b.states, atol=1e-9)


# ---- the convex hull test -------------------------------------------------------------------


def test_hull_against_delaunay_in_3d():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3))
    q = rng.normal(size=(400, 3)) * 1.3
    expect = Delaunay(pts).find_simplex(q) < 0
    np.testing.assert_array_equal(outside_hull(pts, q), expect)


def test_hull_against_delaunay_in_5d_near_the_boundary():
    # queries at 0.8-1.2 times the cloud's points: many decided by the cheap support probes,
    # the rest by the LP; both must agree with qhull
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 5))
    q = pts[rng.integers(0, 200, 300)] * rng.uniform(0.8, 1.2, (300, 1))
    expect = Delaunay(pts).find_simplex(q) < 0
    assert 0.2 < expect.mean() < 0.8
    np.testing.assert_array_equal(outside_hull(pts, q), expect)


def test_hull_rounds_exhausted_fall_back_to_the_exact_lp(monkeypatch):
    # one constraint-generation round cannot decide the queries near the boundary: the LP over
    # all points must, and agree with qhull ("hull test did not converge" crashed
    # expert=offset_free on the default suite)
    import pimpcs.simulation.scenarios as scenarios

    monkeypatch.setattr(scenarios, "HULL_ROUNDS", 1)
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(250, 4))
    q = pts[rng.integers(0, 250, 120)] * rng.uniform(0.95, 1.25, (120, 1))
    expect = Delaunay(pts).find_simplex(q) < 0
    assert 0.2 < expect.mean() < 0.8
    np.testing.assert_array_equal(outside_hull(pts, q), expect)


def test_hull_on_a_flat_cloud_never_cycles():
    # points on a 3-D plane inside 6-D (D's states of a hover-heavy expert are nearly flat in
    # some directions): queries on and just off the plane are decided, never left cycling
    rng = np.random.default_rng(6)
    basis = np.linalg.qr(rng.normal(size=(6, 3)))[0]
    pts = rng.normal(size=(400, 3)) @ basis.T
    on = (rng.normal(size=(60, 3)) * 0.5) @ basis.T
    off = on + 1e-3 * np.linalg.svd(basis.T)[2][-1]  # a normal of the plane
    inner = on[np.linalg.norm(on @ basis, axis=1) < 1.0]  # well inside the cloud's hull
    assert len(inner) > 20 and not outside_hull(pts, inner).any()
    assert outside_hull(pts, off).all()


def test_hull_of_the_6d_cube():
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * 6)).reshape(6, -1).T
    rng = np.random.default_rng(1)
    inside = rng.uniform(0.05, 0.95, (50, 6))
    out = inside.copy()
    out[np.arange(50), rng.integers(0, 6, 50)] = 1.02
    assert not outside_hull(corners, inside).any()
    assert outside_hull(corners, out).all()
    # inside the bounding box but outside the hull: the simplex x_i >= 0, sum x <= 1
    simplex = np.vstack([np.zeros(6), np.eye(6)])
    q = np.full((1, 6), 0.2)  # sum 1.2 > 1
    assert outside_hull(simplex, q).all() and not outside_hull(simplex, q / 2).any()


def test_ood_starts_lie_outside_the_hull_by_a_direct_lp(params):
    rng = np.random.default_rng(2)
    pts = rng.uniform(-1, 1, (500, 6))
    sc = Scenario(name="ood", low=(-1.5,) * 6, high=(1.5,) * 6, outside_hull=True, seed=4)
    case = draw(sc, "test", SplitSettings(n=20, seed=2), 10, params, pts)
    A = np.vstack([pts.T, np.ones(len(pts))])
    for q in case.s0:
        res = linprog(np.zeros(len(pts)), A_eq=A, b_eq=np.append(q, 1), bounds=(0, None))
        assert res.status == 2  # infeasible: not a convex combination of the points


# ---- splits --------------------------------------------------------------------------------


def test_val_and_test_splits_are_disjoint_and_reproducible(params):
    scs = (Scenario(name="nominal", seed=1), Scenario(name="wind", wind=(0.3, 0), seed=2))
    splits = {"val": SplitSettings(n=30, seed=1), "test": SplitSettings(n=40, seed=2)}
    a = draw_splits(scs, splits, 20, params)
    b = draw_splits(scs, splits, 20, params)
    for ca, cb in zip(a["test"], b["test"]):
        np.testing.assert_array_equal(ca.s0, cb.s0)
        assert ca.real.digest() == cb.real.digest()
    for cv, ct in zip(a["val"], a["test"]):
        assert len(cv.s0) == 30 and len(ct.s0) == 40
        rows_v = {tuple(r) for r in cv.s0}
        assert not rows_v & {tuple(r) for r in ct.s0}
    # scenarios with the same box still draw different starts (their own seed)
    assert not np.allclose(a["test"][0].s0, a["test"][1].s0)


def test_splits_with_one_seed_are_refused(params):
    sc = (Scenario(name="nominal"),)
    with pytest.raises(ValueError, match="share"):
        draw_splits(sc, {"val": SplitSettings(5, 3), "test": SplitSettings(5, 3)}, 5, params)


def test_per_seed_test_episodes_are_each_seeds_own_and_stay_disjoint(params):
    scs = (Scenario(name="nominal", seed=1), Scenario(name="wind", wind=(0.3, 0), seed=2))
    shared = {"val": SplitSettings(n=10, seed=1), "test": SplitSettings(n=12, seed=2)}
    own = {"val": shared["val"], "test": SplitSettings(n=12, seed=2, per_seed=True)}
    # off (the default): the training seed changes nothing
    a, b = (draw_splits(scs, shared, 10, params, train_seed=s) for s in (0, 1))
    np.testing.assert_array_equal(a["test"][0].s0, b["test"][0].s0)
    # on: each training seed its own test episodes, reproducible, the val split as before
    s0, s1, s0b = (draw_splits(scs, own, 10, params, train_seed=s) for s in (0, 1, 0))
    for k in range(len(scs)):
        np.testing.assert_array_equal(s0["test"][k].s0, s0b["test"][k].s0)
        assert s0["test"][k].real.digest() == s0b["test"][k].real.digest()
        assert not {tuple(r) for r in s0["test"][k].s0} & {tuple(r) for r in s1["test"][k].s0}
        assert s0["test"][k].real.digest() != s1["test"][k].real.digest()
        assert not np.allclose(s0["test"][k].s0, a["test"][k].s0)  # not the shared draw
        np.testing.assert_array_equal(s0["val"][k].s0, a["val"][k].s0)
    with pytest.raises(ValueError, match=r"eval.split.per_seed=true: .* training seed"):
        draw_splits(scs, own, 10, params)
    # the splits' disjointness is checked as ever: both per seed with one split seed collide
    both = {k: SplitSettings(n=5, seed=3, per_seed=True) for k in ("val", "test")}
    with pytest.raises(ValueError, match="share"):
        draw_splits(scs[:1], both, 5, params, train_seed=4)


@pytest.mark.parametrize(
    "kw,key",
    [
        ({"input_loss": 1.0}, "input_loss"),
        ({"delay": -1}, "delay"),
        ({"gust_tau": 0.0}, "gust_tau"),
        ({"param_scale": {"m": (1.2, 0.8)}}, "param_scale"),
        ({"noise_std": (0.1,) * 5}, "noise_std"),
        ({"low": (0.0,) * 6, "high": (-1.0,) * 6}, "low"),
        ({"wind": (float("nan"), 0.0)}, "wind"),
    ],
)
def test_bad_scenario_settings_name_the_key(params, kw, key):
    with pytest.raises(ValueError, match=key):
        Scenario(name="x", **kw).check(params)  # sizes are checked against the system


def test_low_fast_needs_the_ground_constraint(params):
    """The constraint-critical starts: the stabilizer alone crashes from every one of them,
    and each can still stop above ground at full thrust (so a controller could be safe)."""
    from pathlib import Path

    import yaml

    p = params
    node = yaml.safe_load(
        (Path(__file__).parent.parent / "conf/scenario/planar_quadrotor/low_fast.yaml").read_text()
    )
    sc = Scenario(name="low_fast", **node)
    case = draw(sc, "test", SplitSettings(n=30, seed=2), 60, p)
    r = simulate(lambda y: np.zeros((len(y), 2)), case.s0, p, SimSettings(steps=60), case.real)
    assert (r.states[..., 1] < 0).any(1).all()
    a_up = 2 * p.u_max / p.m - p.g  # both rotors at full thrust, level
    stop = case.s0[:, 4] ** 2 / (2 * a_up)
    assert np.all(stop < case.s0[:, 1]) and np.all(stop > 0.25)
