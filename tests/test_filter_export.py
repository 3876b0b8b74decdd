"""The safety filter's check exported as C: ``filter_check.c`` + ``.h``.

The exported files are compiled with the system compiler (a missing compiler is a failure, not
a skip), called through ctypes on random states and on the states of a closed-loop rollout, and
compared with the Python reference of the filter (:meth:`SafetyFilter.check`), with each of the
three tests recomputed here in numpy, with the torch network and with ``controller.c``; a
plain C99 ``main`` that includes both headers and links ``controller.c`` + ``filter_check.c``
runs the intended loop (the surrogate where the check passes, a fallback where it fails).
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from pimpcs.deploy.c_export import load_c_controller
from pimpcs.deploy.export import export_all
from pimpcs.deploy.filter_check import check_settings
from pimpcs.deploy.filter_export import FilterCNames, export_filter_c, load_c_filter
from pimpcs.evaluation.evaluate import SurrogatePolicy
from pimpcs.evaluation.safety import SafetyFilter, SafetySettings
from pimpcs.expert import MPCSettings
from pimpcs.learn.lyapunov import V
from pimpcs.simulation.scenarios import Scenario, draw_starts
from pimpcs.simulation.simulate import SimSettings, simulate
from pimpcs.systems.base import total_input, violation
from pimpcs.systems.cartpole import CartPole
from pimpcs.util.ccompile import build, compile_c
from tests.reference import plant_step_numpy

# the build the verdicts are compared under: the compiled check's own flags (no FMA contraction,
# so the float operations run in the order the Python reference's run)
FLAGS = ("-ffp-contract=off",)
PLAIN_C99 = ("-std=c99", "-pedantic", "-Wall", "-Werror", "-O2")


def _mlp(n_in, n_out, seed=0, push=0.0):
    import torch

    from pimpcs.learn.model import MLP, ModelSettings

    torch.manual_seed(seed)
    m = MLP(ModelSettings(), n_in, n_out).double()
    with torch.no_grad():
        m.net[-1].weight.mul_(0.2)
        m.net[-1].bias.fill_(push)
    return m.eval()


def _reference_flags(y, u_c, policy, system, P, kw):
    """(B, 3) input, decrease and state tests, each as ``SafetyFilter``'s module doc states it,
    recomputed with the numpy plant (``plant_step_numpy``)."""
    u = total_input(y, u_c, system)
    span = system.u_upper - system.u_lower
    tol = np.where(np.isfinite(span), kw["input_tol"] * np.nan_to_num(span, posinf=0.0), 0.0)
    ok_in = ((u >= system.u_lower - tol) & (u <= system.u_upper + tol)).all(1)
    s = plant_step_numpy(y, u_c, system, kw["substeps"])[0]
    v0, v1 = V(y, P), V(s, P)
    ok_dec = (v1 <= (1.0 - kw["margin"]) * v0) | (v0 <= kw["goal_v"])
    ok_st = np.ones(len(y), dtype=bool)
    for k in range(kw["horizon"]):
        ok_st &= violation(s, system) <= -kw["state_margin"]
        if k + 1 < kw["horizon"]:
            s = plant_step_numpy(s, policy(s), system, kw["substeps"])[0]
    return np.stack([ok_in, ok_dec, ok_st], 1)


def _quad_states(n, seed=0):
    lo, hi = np.array([-4, 0, -1, -3, -3, -3.0]), np.array([4, 9, 1, 3, 3, 3.0])
    s = np.random.default_rng(seed).uniform(lo, hi, (n, 6))
    s[: n // 4] *= 0.05  # near the goal: where the decrease test is waived or tight
    s[n // 4 : n // 2, 1] = np.random.default_rng(seed + 1).uniform(0, 0.3, n // 4)  # low
    s[3 * n // 4 :] *= 3  # far out: the stabilizer's K y alone passes the input limits
    return s


def _cart_states(n, seed=0):
    s = np.random.default_rng(seed).uniform([-2, -0.6, -2, -2], [2, 0.6, 2, 2], (n, 4))
    s[: n // 4] *= 0.05
    s[3 * n // 4 :] *= 3
    return s


CASES = {
    # the configured filter (conf/safety/filter.yaml) on the quadrotor
    "quad-default": dict(sys="quad", push=-0.5, kw=dict(horizon=10, state_margin=0.05)),
    # every setting off its default: substeps, margin, no input tolerance
    "quad-tight": dict(
        sys="quad",
        push=-0.5,
        kw=dict(horizon=5, substeps=2, margin=0.01, state_margin=0.05, input_tol=0.0),
    ),
    # another system size (4 states, 1 input): nothing may assume the quadrotor's
    "cartpole": dict(sys="cart", push=0.3, kw=dict(horizon=8)),
}


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def exported(request, params, tmp_path_factory):
    case = CASES[request.param]
    system = params if case["sys"] == "quad" else CartPole()
    P = np.diag(np.linspace(1.0, 2.0, system.nx))
    model = _mlp(system.nx, system.nu, push=case["push"])
    st = SafetySettings(kind="filter", **case["kw"])
    d = tmp_path_factory.mktemp(request.param)
    paths = export_all(model, d, system, P=P, safety=st)
    compile_c(paths["filter_source"], d / "filter_check.so", FLAGS)
    compile_c(paths["c_source"], d / "controller.so")
    policy = SurrogatePolicy(model)
    filt = SafetyFilter(policy, system, MPCSettings(), P, st, compiled=False)  # Python only
    return dict(
        system=system,
        P=P,
        st=st,
        dir=d,
        paths=paths,
        policy=policy,
        filt=filt,
        c=load_c_filter(d / "filter_check.so", system.nx, system.nu),
        ctrl=load_c_controller(d / "controller.so", system.nx, system.nu),
    )


def _rollout_states(e):
    """The states a closed loop of the bare surrogate visits (every step of 6 episodes)."""
    system = e["system"]
    if system.nx == 6:
        sc = Scenario(low=(-1, 1, -0.2, -1, -1, 0), high=(1, 4, 0.2, 1, 1, 0))
    else:
        sc = Scenario(low=(-0.5, -0.2, 0, 0), high=(0.5, 0.2, 0, 0))
    sim = SimSettings(steps=40)
    s0, real = draw_starts(sc, 6, [5, 6], sim.steps, system)
    r = simulate(e["policy"], s0, system, sim, real)
    s = r.states.reshape(-1, system.nx)
    return s[np.isfinite(s).all(1)]


@pytest.mark.parametrize("where", ["random", "rollout"])
def test_c_check_gives_the_python_filters_verdicts(exported, where):
    e = exported
    system = e["system"]
    y = (_quad_states if system.nx == 6 else _cart_states)(400) if where == "random" else None
    if y is None:
        y = _rollout_states(e)
    u, ok, flags = e["c"](y)
    prop = e["policy"](y)
    assert 0 < ok.sum() < len(ok)  # the check passes at some states and fails at others
    if where == "random":  # and each test fails somewhere (where it alone fails, too); the
        # input test where a stabilizer's K y passes the limits (the cart-pole has none, K = 0)
        tests = slice(None) if system.K.any() else slice(1, None)
        assert (~flags[:, tests]).any(0).all() and (flags.sum(1) == 2).any()
    np.testing.assert_array_equal(ok, e["filt"].check(y, prop))  # the Python reference
    kw = check_settings(e["st"], e["P"], system)
    np.testing.assert_array_equal(flags, _reference_flags(y, prop, e["policy"], system, e["P"], kw))
    np.testing.assert_array_equal(ok, flags.all(1))
    # u_c is the network's proposal, also where the check fails (written, not to be applied)
    np.testing.assert_allclose(u, prop, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u, e["ctrl"](y), rtol=0, atol=1e-12)  # controller.c's


def test_the_c_check_is_the_run_filters_compiled_check(exported):
    """The export is the same CasADi function the run's filter compiles (one definition)."""
    e = exported
    filt = SafetyFilter(e["policy"], e["system"], MPCSettings(), e["P"], e["st"])
    assert filt.compiled is not None
    y = (_quad_states if e["system"].nx == 6 else _cart_states)(200, seed=9)
    u, ok, flags = e["c"](y)
    u2, ok2, flags2 = filt.compiled(y)
    np.testing.assert_array_equal(flags, flags2)
    np.testing.assert_array_equal(ok, ok2)
    np.testing.assert_allclose(u, u2, rtol=0, atol=1e-15)


def test_a_nan_state_falls_back(exported):
    e = exported
    nx = e["system"].nx
    u, ok, flags = e["c"](np.full((1, nx), np.nan))
    assert not ok[0] and not flags.any()


def test_system_json_says_the_filters_settings_and_api(exported, params):
    from pimpcs.evaluation.benchmark import load_controller

    e = exported
    d, system = e["dir"], e["system"]
    sysd = json.loads((d / "system.json").read_text())
    f = sysd["safety_filter"]
    assert f["files"] == ["filter_check.c", "filter_check.h"]
    assert all((d / name).is_file() for name in f["files"])
    assert f["tests"] == ["input", "decrease", "state"]
    assert f["settings"] == check_settings(e["st"], e["P"], system)
    assert f["settings"]["goal_v"] == pytest.approx(e["filt"].goal_v)  # resolved, never null
    np.testing.assert_array_equal(np.array(f["P"]), e["P"])
    assert f["api"]["filtered"] == "int pimpcs_filtered(const double *y, double *u_c)"
    assert f["api"]["tests"] == "int pimpcs_filter_tests(const double *y, double *u_c)"
    # the rest of system.json is the system's, and the folder still loads as a controller
    assert {k: v for k, v in sysd.items() if k != "safety_filter"} == json.loads(
        json.dumps(system.system_dict())
    )
    if system is params:
        load_controller(d, system)
    h = (d / "filter_check.h").read_text()
    assert f"#define PIMPCS_FILTER_NX {system.nx}" in h
    assert f"#define PIMPCS_FILTER_HORIZON {e['st'].horizon}" in h
    for decl in (f["api"]["filtered"], f["api"]["tests"]):
        assert decl + ";" in h


_MAIN = r"""#include <stdio.h>

#include "controller.h"
#include "filter_check.h"

/* stands in for the MPC of the docs' "The filter in C": any constraint-aware fallback */
static void fallback(const double *y, double *u_c)
{
    int i;
    (void)y;
    for (i = 0; i < PIMPCS_NU; ++i) {
        u_c[i] = 0.0; /* u = u_e + K y: the stabilizer alone */
    }
}

static const double Y[%(n)d][PIMPCS_FILTER_NX] = {%(states)s};

int main(void)
{
    double u[PIMPCS_FILTER_NU], u_net[PIMPCS_NU];
    int k, i;
    for (k = 0; k < %(n)d; ++k) {
        int passed = pimpcs_filtered(Y[k], u);
        int bits = pimpcs_filter_tests(Y[k], u);
        if (!passed) {
            fallback(Y[k], u);
        }
        pimpcs_controller(Y[k], u_net); /* the unfiltered surrogate, for comparison */
        printf("%%d %%d", passed, bits);
        for (i = 0; i < PIMPCS_FILTER_NU; ++i) {
            printf(" %%.17g %%.17g", u[i], u_net[i]);
        }
        printf("\n");
    }
    return 0;
}
"""


def test_a_plain_c99_main_links_the_controller_and_the_filter(exported, tmp_path):
    e = exported
    d, nu = e["dir"], e["system"].nu
    y = (_quad_states if e["system"].nx == 6 else _cart_states)(60, seed=4)
    rows = ",\n".join("{" + ", ".join("%.17g" % v for v in row) + "}" for row in y)
    main = tmp_path / "main.c"
    main.write_text(_MAIN % {"n": len(y), "states": rows})
    exe = build(
        [main, d / "controller.c", d / "filter_check.c"],
        tmp_path / "loop",
        (*PLAIN_C99, "-I", str(d)),
    )
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    got = np.array([[float(v) for v in line.split()] for line in out.splitlines()])
    passed, bits = got[:, 0].astype(int), got[:, 1].astype(int)
    u, u_net = got[:, 2::2], got[:, 3::2]
    assert got.shape == (len(y), 2 + 2 * nu)
    ok = e["filt"].check(y, e["policy"](y))
    assert 0 < ok.sum() < len(ok)
    np.testing.assert_array_equal(passed, ok.astype(int))
    np.testing.assert_array_equal(passed, (bits == 7).astype(int))
    np.testing.assert_allclose(u_net, e["policy"](y), rtol=0, atol=1e-12)
    # the surrogate where the check passed (filter_check.c's copy of the network: to rounding)
    np.testing.assert_allclose(u[ok], u_net[ok], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(u[~ok], 0.0)  # the fallback where it failed


def test_no_filter_no_filter_files(params, tmp_path):
    m = _mlp(6, 2)
    paths = export_all(m, tmp_path, params, P=np.eye(6), safety=SafetySettings(kind="none"))
    assert "filter_source" not in paths and not (tmp_path / "filter_check.c").exists()
    sysd = json.loads((tmp_path / "system.json").read_text())
    assert "safety_filter" not in sysd
    with pytest.raises(ValueError, match="needs the system and P"):
        export_all(m, tmp_path / "x", params, safety=SafetySettings(kind="filter"))


def test_custom_c_name_names_the_filter_api(params, tmp_path):
    n = FilterCNames.of("quad_controller")
    assert (n.filtered, n.tests, n.check, n.macro) == (
        "quad_filtered",
        "quad_filter_tests",
        "quad_filter_check",
        "QUAD",
    )
    m = _mlp(6, 2, push=-0.5)
    st = SafetySettings(kind="filter", horizon=3)
    h, c = export_filter_c(m, params, np.eye(6), st, tmp_path, name="quad_controller")
    assert "int quad_filtered(const double *y, double *u_c);" in h.read_text()
    assert "#define QUAD_FILTER_NU 2" in h.read_text()
    compile_c(c, tmp_path / "f.so", FLAGS)
    y = _quad_states(100, seed=2)
    _, ok, _ = load_c_filter(tmp_path / "f.so", 6, 2, name="quad_controller")(y)
    policy = SurrogatePolicy(m)
    ref = SafetyFilter(policy, params, MPCSettings(), np.eye(6), st, compiled=False)
    np.testing.assert_array_equal(ok, ref.check(y, policy(y)))
