import casadi as ca
import numpy as np
import torch

from pimpcs.simulation.simulate import SimSettings, simulate, zero_policy
from pimpcs.systems.planar_quadrotor import NU, NX, QuadrotorParams, euler_step, f, total_thrust
from tests.reference import plant_step_numpy


def _random(rng, n=50):
    s = rng.normal(size=(n, NX)) * [2, 3, 0.8, 2, 2, 3]
    u = rng.uniform(0, 10, size=(n, NU))
    return s, u


def test_numpy_torch_casadi_agree(params, rng):
    s, u = _random(rng)
    ref = f(s, u, params)
    tor = f(torch.tensor(s), torch.tensor(u), params).numpy()
    xs, us = ca.SX.sym("s", NX), ca.SX.sym("u", NU)
    F = ca.Function("f", [xs, us], [f(xs, us, params)])
    cas = np.stack([np.asarray(F(a, b)).ravel() for a, b in zip(s, u)])
    np.testing.assert_allclose(tor, ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cas, ref, rtol=0, atol=1e-9)


def test_total_thrust_and_euler_agree_across_backends(params, rng):
    s, uc = _random(rng, 20)
    ref = euler_step(s, uc, params)
    tor = euler_step(torch.tensor(s), torch.tensor(uc), params).numpy()
    np.testing.assert_allclose(tor, ref, atol=1e-9)
    xs, us = ca.SX.sym("s", NX), ca.SX.sym("u", NU)
    F = ca.Function("u", [xs, us], [total_thrust(xs, us, params)])
    cas = np.stack([np.asarray(F(a, b)).ravel() for a, b in zip(s, uc)])
    np.testing.assert_allclose(cas, total_thrust(s, uc, params), atol=1e-9)


def test_y_equation_is_newton_euler(params):
    # level, thrust 2 m g -> y acceleration +g (paper's printed form would give a different value)
    s = np.zeros(NX)
    u = np.array([params.m * params.g, params.m * params.g])
    assert np.isclose(f(s, u, params)[4], params.g)


def test_hover_is_equilibrium(params):
    s = np.array([1.3, 4.0, 0, 0, 0, 0])  # any position, level and at rest
    u = total_thrust(s, np.zeros(NU), params)
    np.testing.assert_allclose(u, params.u_e)
    np.testing.assert_allclose(f(s, u, params), 0, atol=1e-12)


def test_stabilizer_gain_structure(params):
    K = params.K
    assert K.shape == (NU, NX)
    np.testing.assert_array_equal(K[:, :2], 0)  # no position feedback


def test_stabilizer_alone_recovers_from_tilt(params):
    s0 = np.array([[0.0, 5.0, 0.2, 0.0, 0.0, 0.0], [0.0, 5.0, -0.3, 0.5, -0.5, 0.5]])
    r = simulate(zero_policy(2), s0, params, SimSettings(steps=200))
    final = r.states[:, -1]
    assert np.abs(final[:, 2:]).max() < 1e-3  # level and at rest: hover again
    assert np.all(r.states[:, :, 1] > 3.0)  # it holds altitude, it does not fall


def test_invalid_params_rejected():
    import pytest

    with pytest.raises(ValueError, match="dt_c"):
        QuadrotorParams(dt_c=0.0)


def test_compiled_plant_step_matches_numpy(params, rng):
    from pimpcs.simulation.simulate import plant_step

    s, u = _random(rng, 30)
    u = u - 3.0  # some totals saturate at u_min: the clip must agree too
    a, ua = plant_step(s, u, params, 10)
    b, ub = plant_step_numpy(s, u, params, 10)
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(ua, ub, atol=1e-12)
    a1, _ = plant_step(s[:1], u[:1], params, 10)
    np.testing.assert_allclose(a1, b[:1], atol=1e-12)


def test_plant_as_compiled_c_matches_numpy_and_the_virtual_machine(params, rng, monkeypatch):
    """A batch of >= COMPILE_MIN_BATCH runs the plant as C built by the system compiler: the
    same result as the numpy reference, and bit for bit CasADi's virtual machine; without a
    working compiler the map falls back to the virtual machine."""
    from pimpcs.simulation import simulate as sim_mod

    B = sim_mod.COMPILE_MIN_BATCH + 6
    s, u = _random(rng, B)
    u = u - 3.0
    F = sim_mod._batched("nominal", params, 10, B)
    assert F.class_name() == "External"  # compiled, not CasADi's Map
    a, ua = sim_mod.plant_step(s, u, params, 10)
    b, ub = plant_step_numpy(s, u, params, 10)
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(ua, ub, atol=1e-12)
    vm = sim_mod._plant(params, 10).map(B)
    x, xu = (np.asarray(v).T for v in vm(s.T, u.T))
    assert np.array_equal(a, x) and np.array_equal(ua, xu)
    k = len(params.mismatch_params) + params.nw
    th = rng.uniform(0.7, 1.3, (B, k)).T
    Fp = sim_mod._batched("perturbed", params, 10, B)
    vp = sim_mod._perturbed_plant(params, 10).map(B)
    assert np.array_equal(np.asarray(Fp(s.T, ua.T, th)), np.asarray(vp(s.T, ua.T, th)))

    def broken(*a, **k):
        raise RuntimeError("cc: not found")

    monkeypatch.setattr(sim_mod, "compile_c", broken)
    monkeypatch.setattr(sim_mod, "_NO_CC", [])
    sim_mod._batched.cache_clear()
    try:
        assert sim_mod._batched("nominal", params, 10, B + 1).class_name() == "Map"
        a2, _ = sim_mod.plant_step(s[:1].repeat(B + 1, 0), u[:1].repeat(B + 1, 0), params, 10)
        np.testing.assert_allclose(a2[0], b[0], atol=1e-12)
    finally:
        sim_mod._batched.cache_clear()
