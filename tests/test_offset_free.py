"""The offset-free, delay-aware MPC expert (pimpcs.expert.estimation, expert=offset_free).

Checked against independent expectations: the closed-form steady state of the quadrotor and of
the cart-pole under a constant disturbance, the disturbance each constant mismatch amounts to
(a force F: F/m; a mass scale s: g(1 - s) at hover; a weak rotor: from the torque and thrust
balances), the true state of a delayed plant, and direct comparisons with the nominal MPC in
the same episode.
"""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from pimpcs.expert.estimation import (
    Estimator,
    disturbance_matrix,
    model_step,
    target_problem,
)
from pimpcs.expert.mpc import NMPC, MPCSettings
from pimpcs.simulation.scenarios import Realization
from pimpcs.simulation.simulate import SimSettings, plant_step, simulate
from pimpcs.systems.base import rk4
from pimpcs.systems.cartpole import CartPole
from pimpcs.systems.planar_quadrotor import PlanarQuadrotor

QUAD = PlanarQuadrotor()
CART = CartPole()
BASE = MPCSettings(backend="interpreted")
OFFSET_FREE = replace(BASE, disturbance_model=True)
S0 = np.array([2.0, 5.0, 0.0, 0.0, 0.0, 0.0])
STEPS = 300  # 15 s: both MPCs have settled (the nominal one at its offset)
M, G = QUAD.m, QUAD.g


def _episode(system, settings, s0, steps, *, scale=None, wind=None, eff=None, delay=0):
    """One perturbed episode: (rollout, the NMPC after it)."""
    real = Realization.nominal(1, steps, system)
    if scale is not None:
        real.scale[:] = scale
    if wind is not None:
        real.wind[:] = wind
    if eff is not None:
        real.eff[:] = eff
    real.delay[:] = delay
    mpc = NMPC(system, settings)
    r = simulate(mpc, np.asarray(s0, dtype=float)[None], system, SimSettings(steps=steps), real)
    return r, mpc


_CACHE: dict = {}


def _quad(kind: str, offset_free: bool):
    """The quadrotor episodes of the tests below, each simulated once per session."""
    key = (kind, offset_free)
    if key not in _CACHE:
        perturbation = {
            "wind": dict(wind=(0.5, 0.0)),
            "light": dict(scale=(0.8, 1.0, 1.0)),
            "heavy": dict(scale=(1.2, 1.0, 1.0)),
            "weak_rotor": dict(eff=(0.85, 1.0)),
        }[kind]
        st = OFFSET_FREE if offset_free else BASE
        _CACHE[key] = _episode(QUAD, st, S0, STEPS, **perturbation)
    return _CACHE[key]


def _target(system, d, settings=OFFSET_FREE):
    """Solve the steady-state target problem for the disturbance ``d``: (z, success)."""
    st = settings.for_system(system)
    solver, lbx, ubx, lbg = target_problem(system, st)
    z0 = np.clip(np.concatenate([np.zeros(system.nx), system.u_e]), lbx, ubx)
    sol = solver(x0=z0, p=np.asarray(d, dtype=float), lbx=lbx, ubx=ubx, lbg=lbg, ubg=lbg)
    return np.asarray(sol["x"], dtype=float).ravel(), bool(solver.stats()["success"])


# ---- the disturbance model --------------------------------------------------------------------


def test_disturbance_enters_on_the_velocity_states():
    E = disturbance_matrix(QUAD)
    expected = np.zeros((6, 3))
    expected[3, 0] = expected[4, 1] = expected[5, 2] = 1.0
    np.testing.assert_array_equal(E, expected)
    np.testing.assert_array_equal(disturbance_matrix(CART), np.eye(4)[:, 2:])
    toy = SimpleNamespace(name="toy", nx=2, velocity_states=())
    with pytest.raises(ValueError, match="velocity_states"):
        disturbance_matrix(toy)


def test_model_step_is_the_plant_under_the_equivalent_force():
    # A disturbance acceleration d on (xdot, ydot) is the external force m d: one model period
    # equals one RK4 period of the plant's own ODE under that force; d = 0 is the nominal model.
    F = model_step(QUAD)
    s = np.array([0.3, 1.0, 0.2, -0.4, 0.5, 0.3])
    u = np.array([2.2, 2.6])
    d = np.array([0.7, -0.3, 0.0])
    x, Gd = F(s, u, d)
    x = np.asarray(x).ravel()
    ref = np.asarray(rk4(s, u, QUAD, QUAD.dt_c, w=M * d[:2])).ravel()
    np.testing.assert_allclose(x, ref, rtol=0, atol=1e-12)
    x0 = np.asarray(F(s, u, np.zeros(3))[0]).ravel()
    np.testing.assert_allclose(x0, np.asarray(rk4(s, u, QUAD, QUAD.dt_c)).ravel(), atol=1e-12)
    # dF/dd against central differences
    Gd, h = np.asarray(Gd), 1e-6
    fd = np.column_stack(
        [
            (np.asarray(F(s, u, d + h * e)[0]) - np.asarray(F(s, u, d - h * e)[0])).ravel()
            / (2 * h)
            for e in np.eye(3)
        ]
    )
    np.testing.assert_allclose(Gd, fd, atol=1e-7)


# ---- the steady-state target against the closed form -------------------------------------------


@pytest.mark.parametrize("a", [0.0, 1.0, -2.0, 3.0])
def test_target_under_a_horizontal_disturbance_is_the_tilted_hover(a):
    # -sin(th) T/m + a = 0, cos(th) T/m - g = 0: tan(th) = a/g, T = m sqrt(g^2 + a^2), equal
    # rotors; at rest on the pad (x = 0), the height at the tightened ground (the margin 0.05)
    z, ok = _target(QUAD, (a, 0.0, 0.0))
    assert ok
    x_s, v_s = z[:6], z[6:]
    np.testing.assert_allclose(np.tan(x_s[2]), a / G, atol=1e-8)
    np.testing.assert_allclose(v_s.sum(), M * np.hypot(G, a), rtol=1e-8)
    np.testing.assert_allclose(v_s[0], v_s[1], atol=1e-8)
    np.testing.assert_allclose(x_s[:2], (0.0, BASE.constraint_margin), atol=1e-8)
    np.testing.assert_allclose(x_s[3:], 0.0, atol=1e-8)


def test_target_under_a_general_disturbance():
    # d = (a_x, a_y, a_th): tan(th) = a_x/(g - a_y), T = m sqrt(a_x^2 + (g - a_y)^2) and the
    # torque balance L (u_R - u_L)/J + a_th = 0
    ax, ay, ath = 1.0, 0.5, 20.0
    z, ok = _target(QUAD, (ax, ay, ath))
    assert ok
    x_s, v_s = z[:6], z[6:]
    np.testing.assert_allclose(np.tan(x_s[2]), ax / (G - ay), rtol=1e-8)
    np.testing.assert_allclose(v_s.sum(), M * np.hypot(ax, G - ay), rtol=1e-8)
    np.testing.assert_allclose(v_s[0] - v_s[1], -ath * QUAD.J / QUAD.L, rtol=1e-8)
    np.testing.assert_allclose(x_s[:2], (0.0, BASE.constraint_margin), atol=1e-8)


def test_a_disturbance_beyond_the_input_box_has_no_target_and_the_last_one_is_kept():
    # d_y = -4g needs 5 m g of thrust; the rotors give at most 2 x 2 m g
    _, ok = _target(QUAD, (0.0, -4 * G, 0.0))
    assert not ok
    est = Estimator(QUAD, OFFSET_FREE.for_system(QUAD))
    x_s, v_s = est.x_s.copy(), est.v_s.copy()
    np.testing.assert_allclose(v_s, QUAD.u_e, rtol=1e-8)  # d_hat = 0: hover on the pad
    failures = est.target_failures
    est.d_hat = np.array([0.0, -4 * G, 0.0])
    est._solve_target()
    assert est.target_failures == failures + 1
    np.testing.assert_array_equal(est.x_s, x_s)
    np.testing.assert_array_equal(est.v_s, v_s)


# ---- constant mismatches rejected, with the closed-form disturbance ----------------------------


def _landed_on_the_pad(states):
    return bool(QUAD.in_goal(states[-1])) and abs(states[-1, 0]) < 0.02 and states[-1, 1] < 0.1


def test_constant_wind_is_rejected_and_estimated():
    F_x = 0.5
    nom, _ = _quad("wind", False)
    r, mpc = _quad("wind", True)
    est = mpc.estimator
    # the nominal MPC is blown off the pad; the offset-free one lands at its centre
    assert abs(nom.states[0, -1, 0]) > 0.5 and not QUAD.in_goal(nom.states[0, -1])
    assert _landed_on_the_pad(r.states[0])
    np.testing.assert_allclose(est.d_hat, (F_x / M, 0.0, 0.0), rtol=1e-2, atol=1e-6)
    # leaning into the wind: tan(theta) = F/(m g), thrust sqrt((m g)^2 + F^2), in the target
    # and in the plant
    lean = np.arctan(F_x / (M * G))
    np.testing.assert_allclose(est.x_s[2], lean, rtol=1e-2)
    np.testing.assert_allclose(r.states[0, -1, 2], lean, rtol=1e-2)
    np.testing.assert_allclose(r.u[0, -1].sum(), np.hypot(M * G, F_x), rtol=1e-2)
    assert not mpc.stats or all(s.success for s in mpc.stats)


@pytest.mark.parametrize("kind, s", [("light", 0.8), ("heavy", 1.2)])
def test_mass_error_is_rejected_and_estimated(kind, s):
    r, mpc = _quad(kind, True)
    est = mpc.estimator
    assert _landed_on_the_pad(r.states[0])
    # T/m - g + d = 0 at the plant's hover thrust T = s m g: d = g (1 - s)
    np.testing.assert_allclose(est.d_hat[1], G * (1 - s), rtol=1e-2)
    np.testing.assert_allclose(est.d_hat[[0, 2]], 0.0, atol=1e-2)
    np.testing.assert_allclose(est.v_s.sum(), s * M * G, rtol=1e-2)
    np.testing.assert_allclose(r.u[0, -1].sum(), s * M * G, rtol=1e-2)


def test_the_nominal_mpc_hovers_above_the_pad_when_the_payload_is_lighter():
    nom, _ = _quad("light", False)
    r, _ = _quad("light", True)
    assert nom.states[0, -1, 1] > 1.0 and not QUAD.in_goal(nom.states[0, -1])
    assert r.states[0, -1, 1] < 0.1


def test_weak_rotor_is_rejected_and_estimated():
    e = 0.85  # the right rotor gives 85 % of its command
    nom, _ = _quad("weak_rotor", False)
    r, mpc = _quad("weak_rotor", True)
    assert abs(nom.states[0, -1, 0]) > 0.5 and not QUAD.in_goal(nom.states[0, -1])
    assert _landed_on_the_pad(r.states[0])
    # at rest the plant's thrusts balance (e u_R = u_L = m g / 2), so the commands are
    # u_R = m g / (2 e), u_L = m g / 2: the model sees d_y = g - (u_R + u_L)/m and
    # d_th = -L (u_R - u_L)/J
    u_R, u_L = M * G / (2 * e), M * G / 2
    d_y, d_th = G - (u_R + u_L) / M, -QUAD.L * (u_R - u_L) / QUAD.J
    np.testing.assert_allclose(mpc.estimator.d_hat[1:], (d_y, d_th), rtol=1e-2)
    np.testing.assert_allclose(r.u[0, -1], QUAD.u_e, rtol=1e-2)  # what the rotors produce


# ---- the delay predictor -----------------------------------------------------------------------


def _record_predictions(mpc):
    """Wrap the estimator's state() to keep each state the MPC solves from."""
    out, state = [], mpc.estimator.state

    def recorded(y):
        s = state(y)
        out.append(np.array(s, dtype=float))
        return s

    mpc.estimator.state = recorded
    return out


def test_delay_predictor_recovers_the_true_current_state():
    steps = 200
    real = Realization.nominal(1, steps, QUAD)
    real.delay[:] = 1
    mpc = NMPC(QUAD, replace(BASE, delay=1))
    assert mpc.estimator is not None and not mpc.settings.disturbance_model
    pred = _record_predictions(mpc)
    r = simulate(mpc, S0[None], QUAD, SimSettings(steps=steps), real)
    pred = np.array(pred)
    assert pred.shape == (steps, 6)
    # y_k = s_{k-1}, moved on by the input commanded at k-1: the state at k (the model is one
    # RK4 step where the plant takes ten: agreement to the integration error)
    np.testing.assert_allclose(pred, r.states[0, :steps], rtol=0, atol=1e-3)
    np.testing.assert_array_equal(mpc.estimator.d_hat, 0.0)  # no disturbance model


def test_delay_aware_mpc_lands_where_the_nominal_one_flips():
    steps = 200
    nom, _ = _episode(QUAD, BASE, S0, steps, delay=1)
    r, _ = _episode(QUAD, replace(BASE, delay=1), S0, steps, delay=1)
    assert QUAD.lost(nom.states[0]).any()  # flipped past 90 degrees
    assert not QUAD.in_goal(nom.states[0, -1])
    assert not QUAD.lost(r.states[0]).any()
    assert QUAD.in_goal(r.states[0, -1])
    assert np.abs(r.states[0, :, 2]).max() < 0.5


def test_offset_free_and_delay_aware_together_reject_wind_behind_a_delay():
    F_x = 0.5
    r, mpc = _episode(QUAD, replace(OFFSET_FREE, delay=1), S0, STEPS, wind=(F_x, 0.0), delay=1)
    assert _landed_on_the_pad(r.states[0])
    np.testing.assert_allclose(mpc.estimator.d_hat, (F_x / M, 0.0, 0.0), rtol=1e-2, atol=1e-6)
    # the delay predictor alone still has the wind's offset
    r0, _ = _episode(QUAD, replace(BASE, delay=1), S0, STEPS, wind=(F_x, 0.0), delay=1)
    assert abs(r0.states[0, -1, 0]) > 0.5


# ---- the cart-pole under a steady push ---------------------------------------------------------


def test_cartpole_push_centres_the_cart_only_with_the_disturbance_model():
    F_w, steps = 1.0, 200
    s0 = np.array(CART.test_cases[1])
    nom, _ = _episode(CART, BASE, s0, steps, wind=F_w)
    r, mpc = _episode(CART, OFFSET_FREE, s0, steps, wind=F_w)
    # the nominal MPC holds the pole up but leaves the cart pushed out of the goal
    assert abs(nom.states[0, -1, 0]) > CART.goal_x and not CART.in_goal(nom.states[0, -1])
    assert abs(nom.states[0, -1, 1]) < CART.goal_theta
    assert abs(r.states[0, -1, 0]) < 0.02 and CART.in_goal(r.states[0, -1])
    np.testing.assert_allclose(r.states[0, -1, 2:], 0.0, atol=1e-3)
    # at rest upright the motor cancels the push (in both), the target says so
    np.testing.assert_allclose(r.u[0, -1], -F_w, rtol=1e-2)
    np.testing.assert_allclose(nom.u[0, -1], -F_w, rtol=1e-2)
    np.testing.assert_allclose(mpc.estimator.v_s, -F_w, rtol=1e-2)
    np.testing.assert_allclose(mpc.estimator.x_s, 0.0, atol=1e-6)
    # the push as accelerations at theta = 0: xdd = F/mt - m l thdd / mt,
    # thdd = -(F/mt) / (l (4/3 - m/mt))
    Mc, mp, lp = CART.M, CART.m, CART.l
    mt = Mc + mp
    thdd = -(F_w / mt) / (lp * (4.0 / 3.0 - mp / mt))
    xdd = F_w / mt - mp * lp * thdd / mt
    np.testing.assert_allclose(mpc.estimator.d_hat, (xdd, thdd), rtol=1e-2)


# ---- settings and configs ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(backend="generated"), "expert.backend=generated"),
        (dict(solver="fatrop"), "expert.solver=fatrop"),
        (dict(solver="fatrop", fallback=None), "expert.solver=fatrop"),
        (dict(fallback="fatrop"), "expert.fallback=fatrop"),
    ],
)
def test_offset_free_settings_that_cannot_run_are_named(kwargs, key):
    with pytest.raises(ValueError, match=key):
        MPCSettings(disturbance_model=True, **kwargs)
    MPCSettings(disturbance_model=False, **kwargs)  # fine without the disturbance model


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(delay=-1), "expert.delay"),
        (dict(observer_gain=0.0), "expert.observer_gain"),
        (dict(observer_gain=1.5), "expert.observer_gain"),
    ],
)
def test_estimator_settings_are_validated(kwargs, key):
    with pytest.raises(ValueError, match=key):
        MPCSettings(**kwargs)


def test_offset_free_runs_interpreted_under_auto():
    mpc = NMPC(QUAD, MPCSettings(disturbance_model=True))  # backend auto
    assert mpc.backend == "interpreted"
    assert isinstance(mpc.estimator, Estimator)


def test_expert_offset_free_composes():
    from pimpcs.config import ConfigError, build_spec
    from tests.test_configs import _compose

    st = build_spec(_compose(["expert=offset_free"])).foundation.expert
    assert st.disturbance_model is True and st.estimates
    assert st.delay == 0 and st.observer_gain == 0.2
    assert st.q == QUAD.default_q and st.r == QUAD.default_r
    st = build_spec(_compose(["expert=offset_free", "expert.delay=1"])).foundation.expert
    assert st.delay == 1 and st.disturbance_model is True
    assert build_spec(_compose([])).foundation.expert.disturbance_model is False
    with pytest.raises(ConfigError, match="expert.backend=generated"):
        build_spec(_compose(["expert=offset_free", "expert.backend=generated"]))


# ---- the default path is unchanged -------------------------------------------------------------


def test_default_mpc_has_no_estimator_and_calls_solve():
    a, b = NMPC(QUAD, BASE), NMPC(QUAD, BASE)
    assert a.estimator is None and not a.settings.estimates and not a.settings.disturbance_model
    s_a = s_b = S0[None].copy()
    for _ in range(15):
        u_call = a(s_a)
        u_solve, stats = b.solve(s_b[0])
        assert stats.success
        np.testing.assert_array_equal(u_call, u_solve[None, :])
        s_a, _ = plant_step(s_a, u_call, QUAD, 10)
        s_b, _ = plant_step(s_b, u_solve[None, :], QUAD, 10)
    np.testing.assert_array_equal(s_a, s_b)


# ---- the estimator's edges ---------------------------------------------------------------------


def test_estimator_accepts_settings_with_the_systems_default_weights():
    est = Estimator(QUAD, OFFSET_FREE)  # q, r null: the system's defaults
    np.testing.assert_allclose(est.v_s, QUAD.u_e, rtol=1e-8)


def test_no_target_failures_without_any_mismatch():
    _, mpc = _episode(QUAD, OFFSET_FREE, S0, 150)
    assert mpc.estimator.target_failures == 0
