"""The runtime safety filter and the Clopper-Pearson certificate."""

import math

import numpy as np
import pytest
from scipy.stats import beta, binomtest

from pimpcs.evaluation.safety import (
    SafetyFilter,
    SafetySettings,
    certificate,
    episodes_needed,
    lower_bound,
)
from pimpcs.expert import NMPC, MPCSettings
from pimpcs.expert.data import expert_rollouts
from pimpcs.learn.lyapunov import V
from pimpcs.simulation.metrics import safes, successes
from pimpcs.simulation.scenarios import Realization, Scenario, draw_starts
from pimpcs.simulation.simulate import SimSettings, simulate
from pimpcs.systems.planar_quadrotor import NU
from pimpcs.util.cache import ArtifactCache
from tests.reference import plant_step_numpy

P = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])


@pytest.mark.parametrize("k,n", [(95, 100), (100, 100), (0, 30), (37, 50)])
@pytest.mark.parametrize("delta", [0.05, 0.01])
def test_bound_is_scipys_exact_one_sided_interval(k, n, delta):
    want = binomtest(k, n, alternative="greater").proportion_ci(1 - delta, method="exact").low
    assert lower_bound(k, n, delta) == pytest.approx(want, abs=1e-12)
    # and the textbook form: the delta quantile of Beta(k, n - k + 1)
    closed = 0.0 if k == 0 else beta.ppf(delta, k, n - k + 1)
    assert lower_bound(k, n, delta) == pytest.approx(closed, abs=1e-9)


def test_episodes_needed_matches_the_closed_form():
    # all successes: delta^(1/n) >= target  <=>  n >= ln(delta) / ln(target); 59 for 95%/5%
    assert episodes_needed(0.95, 0.05) == 59 == math.ceil(math.log(0.05) / math.log(0.95))
    n = episodes_needed(0.9, 0.05, rate=0.97)
    assert lower_bound(math.floor(0.97 * n), n, 0.05) >= 0.9
    assert lower_bound(math.floor(0.97 * (n - 1)), n - 1, 0.05) < 0.9
    assert episodes_needed(0.9, 0.05, rate=0.85) == -1


def test_certificate_counts_outcomes():
    c = certificate(np.array([1] * 98 + [0, 0], bool), np.ones(100, bool), 0.05)
    assert c["n_episodes"] == 100
    assert c["success_lcb"] == pytest.approx(lower_bound(98, 100, 0.05))
    assert c["safe_lcb"] == pytest.approx(0.05 ** (1 / 100))


class Biased:
    """An LQR-like policy with a downward push: its actions fail the checks now and then."""

    def __init__(self, p, push):
        self.p, self.push = p, push

    def __call__(self, s):
        s = np.atleast_2d(s)
        u = -0.3 * s[:, [1]] - 0.5 * s[:, [4]] + self.push
        return np.hstack([u, u])


def _episodes(sys, n=3, steps=40):
    sc = Scenario(low=(-1, 0.6, 0, 0, -1.5, 0), high=(1, 1.2, 0, 0, -0.5, 0))
    return draw_starts(sc, n, [5, 6], steps, sys)


def test_fallback_exactly_where_the_check_fails_and_never_a_rejected_step(params):
    sim = SimSettings(steps=40)
    st = SafetySettings(kind="filter", horizon=5)
    mpc = MPCSettings()
    s0, real = _episodes(params)
    inner = Biased(params, -0.8)
    filt = SafetyFilter(inner, params, mpc, P, st)
    seen = []

    class Spy:
        def set_active(self, a):
            filt.set_active(a)

        def __call__(self, y):
            u = filt(y)
            seen.append((y.copy(), inner(y), u.copy()))
            return u

    simulate(Spy(), s0, params, sim, real)
    checks, fbs = np.array(filt.checks), np.array(filt.fallbacks)
    assert fbs.any() and checks.any()  # both paths were exercised
    assert not (checks & fbs).any()  # never both
    for (y, prop, u), ok, fb in zip(seen, checks, fbs):
        active = ok | fb
        assert (fb == (active & ~filt.check(y, prop))).all()  # fallback <=> check fails
        np.testing.assert_array_equal(u[ok], prop[ok])  # a passed step is the surrogate's
        assert (np.abs(u[fb] - prop[fb]).max(1, initial=0) > 1e-9).all()  # a rejected: never
        for i in np.flatnonzero(ok):  # independent recheck of what was let through
            uu = params.u_e + params.K @ y[i] + prop[i]
            tol = st.input_tol * (params.u_max - params.u_min)
            assert (uu >= params.u_min - tol).all() and (uu <= params.u_max + tol).all()
            s1, _ = plant_step_numpy(y[i][None], prop[i][None], params, st.substeps)
            assert s1[0, 1] >= 0
            assert V(s1[0], P) <= V(y[i], P) or V(y[i], P) <= filt.goal_v
        for i in np.flatnonzero(fb):  # the MPC's action at that state
            direct, _ = NMPC(params, mpc).solve(y[i])
            np.testing.assert_allclose(u[i], direct, atol=2e-3)
    assert filt.fallback_rate() == pytest.approx(fbs.sum() / (checks | fbs).sum())


def test_always_failing_controller_falls_back_always_and_gets_the_mpcs_rates(params, tmp_path):
    sim = SimSettings(steps=60)
    mpc = MPCSettings()
    s0 = np.array([[1.0, 3.0, 0, 0, 0, 0], [-0.5, 2.0, 0, 0, 0, 0]])
    real = Realization.nominal(2, sim.steps, params)

    def wild(s):
        return np.full((len(s), NU), 50.0)  # far past the thrust limits: every check fails

    filt = SafetyFilter(wild, params, mpc, P, SafetySettings(kind="filter"))
    r = simulate(filt, s0, params, sim, real)
    assert filt.fallback_rate() == 1.0
    ref, _, _ = expert_rollouts(ArtifactCache(tmp_path), params, mpc, sim, s0, 1, real=real)
    np.testing.assert_allclose(r.states, ref.states, atol=1e-6)
    np.testing.assert_array_equal(successes(r.states, params), successes(ref.states, params))
    np.testing.assert_array_equal(safes(r.states, params), safes(ref.states, params))


def test_bad_safety_settings_name_the_key():
    with pytest.raises(ValueError, match="safety.kind"):
        SafetySettings(kind="shield")
    with pytest.raises(ValueError, match="safety.horizon"):
        SafetySettings(horizon=0)


@pytest.mark.slow
def test_tracked_run_with_the_filter_logs_fallback_latency_and_bounds(tmp_path, tiny_cache):
    from tests.cli import TINY, mlflow_runs, run_cli

    p = run_cli(
        [
            *TINY,
            tiny_cache,
            "scenario=[planar_quadrotor/nominal,planar_quadrotor/wind]",
            "safety=filter",
        ],
        tmp_path,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    client, runs = mlflow_runs(tmp_path / "mlflow.db")
    m = runs[0].data.metrics
    for sc in ("nominal", "wind"):
        assert 0 <= m[f"{sc}/fallback_rate"] <= 1
        # a mean may exceed the p99 (one slow step of a few hundred on a busy machine): no
        # order between them; the check's own p99 is at least its median
        assert m[f"{sc}/filter_step_ms_p99"] > 0 and m[f"{sc}/filter_step_ms_mean"] > 0
        assert m[f"{sc}/filter_check_us_p99"] >= m[f"{sc}/filter_check_us_median"] > 0
        for k in ("success_rate", "safe_rate", "success_lcb", "safe_lcb"):
            assert f"unfiltered/{sc}/{k}" in m
        n = m[f"{sc}/n_episodes"]
        k = round(m[f"{sc}/safe_rate"] * n)
        assert m[f"{sc}/safe_lcb"] == pytest.approx(lower_bound(k, int(n), 0.05))
    assert 0 <= m["filter/fallback_rate"] <= 1
    # the run exports the filter's check as C beside controller.c, its settings in system.json
    import json
    from pathlib import Path

    from pimpcs.deploy.c_export import load_c_controller
    from pimpcs.deploy.filter_export import load_c_filter
    from pimpcs.util.ccompile import compile_c

    art = Path(client.download_artifacts(runs[0].info.run_id, "", str(tmp_path / "art")))
    ctrl = art / "controller"
    f = json.loads((ctrl / "system.json").read_text())["safety_filter"]
    assert (f["settings"]["horizon"], f["settings"]["state_margin"]) == (10, 0.05)  # the conf's
    np.testing.assert_array_equal(f["P"], json.loads((art / "P.json").read_text()))
    compile_c(ctrl / "filter_check.c", tmp_path / "filter.so", ("-pedantic", "-Wall", "-Werror"))
    compile_c(ctrl / "controller.c", tmp_path / "controller.so")
    y = np.array([[1.0, 3.0, 0, 0, 0, 0], [0.05, 0.1, 0, 0, -2.0, 0]])
    u, _, _ = load_c_filter(tmp_path / "filter.so", 6, NU)(y)
    u_net = load_c_controller(tmp_path / "controller.so", 6, NU)(y)
    np.testing.assert_allclose(u, u_net, rtol=0, atol=1e-12)  # the same network, to rounding
    # and its fallback, the run's expert as C (tests/test_mpc_export.py compiles and runs it)
    mf = json.loads((ctrl / "system.json").read_text())["mpc_fallback"]
    assert mf["files"] == ["mpc_expert.c", "mpc_fallback.c", "mpc_fallback.h"]
    assert all((ctrl / name).is_file() for name in mf["files"])
    assert (mf["settings"]["horizon"], mf["settings"]["max_iter"]) == (20, 50)  # the conf's


# ---- the compiled check and the accountable fallback -----------------------------------------


def _mlp(seed=0, push=0.0):
    import torch

    from pimpcs.learn.model import MLP, ModelSettings

    torch.manual_seed(seed)
    m = MLP(ModelSettings(), 6, NU).double()
    with torch.no_grad():
        m.net[-1].weight.mul_(0.2)
        m.net[-1].bias.fill_(push)
    return m


def _states(n, seed=0):
    lo, hi = np.array([-4, 0, -1, -3, -3, -3.0]), np.array([4, 9, 1, 3, 3, 3.0])
    s = np.random.default_rng(seed).uniform(lo, hi, (n, 6))
    s[: n // 4] *= 0.05  # near the goal: where the decrease test is waived or tight
    s[n // 4 : n // 2, 1] = np.random.default_rng(seed + 1).uniform(0, 0.3, n // 4)  # low
    return s


@pytest.mark.parametrize(
    "kw",
    [
        dict(horizon=10),
        dict(horizon=5, substeps=2, margin=0.01, state_margin=0.05, input_tol=0.0),
        dict(horizon=1, goal_v=0.0),
    ],
)
def test_compiled_check_gives_the_python_checks_verdicts(params, kw):
    from pimpcs.evaluation.evaluate import SurrogatePolicy

    for push in (0.0, -1.0):
        policy = SurrogatePolicy(_mlp(push=push))
        st = SafetySettings(kind="filter", **kw)
        filt = SafetyFilter(policy, params, MPCSettings(), P, st)
        assert filt.compiled is not None
        y = _states(400)
        u, ok, flags = filt.compiled(y)
        np.testing.assert_allclose(u, policy(y), atol=1e-12)
        np.testing.assert_array_equal(ok, filt.check(y, policy(y)))  # the reference
        assert 0 < ok.sum() < len(ok)  # both verdicts met
        for i in range(0, len(y), 37):  # one episode per call: the ctypes path, same verdict
            u1, ok1, _ = filt.compiled(y[i : i + 1])
            np.testing.assert_allclose(u1[0], u[i], atol=1e-12)
            assert ok1[0] == ok[i]


@pytest.mark.parametrize("n", [1, 2])  # one episode: the ctypes row path; two: the map
def test_compiled_filter_flies_as_the_python_filter(params, n):
    from pimpcs.evaluation.evaluate import SurrogatePolicy

    sim = SimSettings(steps=30)
    st = SafetySettings(kind="filter", horizon=5)
    s0, real = _episodes(params, n=n, steps=sim.steps)
    policy = SurrogatePolicy(_mlp(push=-0.5))
    runs = []
    for compiled in (True, False):
        filt = SafetyFilter(policy, params, MPCSettings(), P, st, compiled=compiled)
        assert (filt.compiled is not None) == compiled
        r = simulate(filt, s0, params, sim, real)
        runs.append((r, np.array(filt.checks), np.array(filt.fallbacks)))
    (a, ca_, fa), (b, cb, fb) = runs
    np.testing.assert_array_equal(ca_, cb)
    np.testing.assert_array_equal(fa, fb)
    assert fa.any() and ca_.any()
    np.testing.assert_allclose(a.states, b.states, atol=1e-9)


def test_a_failed_fallback_solve_is_counted_and_handled_by_the_rule(params, monkeypatch):
    from pimpcs.expert.mpc import SolveStats

    st = SafetySettings(kind="filter", horizon=3)

    def wild(s):
        return np.full((len(s), NU), 50.0)  # every check fails: the MPC acts at every step

    filt = SafetyFilter(wild, params, MPCSettings(), P, st)
    ex = filt.expert
    real_solve = ex.solve
    fail_at = {1, 2, 4}  # steps whose solve fails (1 and 4 after a good step, 2 after a bad)
    seen = {}

    def solve(y):
        u, stats = real_solve(y)
        if filt.step in fail_at:
            return np.full(NU, 123.0), SolveStats("sqpmethod", False, "Maximum_Iterations", 50, 0.0)
        seen[filt.step] = ex.warm_state()[0].copy()  # the plan of a successful solve
        return u, stats

    monkeypatch.setattr(ex, "solve", solve)
    y = np.array([[1.0, 3.0, 0, 0, 0, 0]])
    n = params.nx + params.nu
    out = []
    for k in range(6):
        out.append(filt(y + 0.01 * k)[0])
    assert filt.fallback_failures() == 3
    assert [s[2] for s in filt.solves] == [k not in fail_at for k in range(6)]
    assert filt.solves[1][3] == "Maximum_Iterations"

    def planned(w):  # the plan's stage-1 correction: v_1 - u_e - K x_1 (layout x0 v0 x1 v1 ..)
        return w[n + params.nx : n + n] - params.u_e - params.K @ w[n : n + params.nx]

    # step 1: the plan of step 0's solve, its next correction; step 2: no fresh plan, u_c = 0
    np.testing.assert_allclose(out[1], planned(seen[0]))
    np.testing.assert_array_equal(out[2], np.zeros(NU))
    np.testing.assert_allclose(out[4], planned(seen[3]))
    assert not any(np.allclose(u, 123.0) for u in out)  # a failed solve's output never applied


def test_latency_reports_the_check_apart_from_the_fallback(params):
    from pimpcs.evaluation.evaluate import SurrogatePolicy
    from pimpcs.evaluation.safety import filter_latency

    sim = SimSettings(steps=15)
    s0, real = _episodes(params, n=1, steps=sim.steps)
    filt = SafetyFilter(
        SurrogatePolicy(_mlp(push=-0.5)),
        params,
        MPCSettings(),
        P,
        SafetySettings(kind="filter", horizon=5),
    )
    m = filter_latency(filt, s0, real, sim)
    assert m["filter_step_ms_p99"] >= m["filter_step_ms_mean"] > 0
    assert m["filter_check_us_p99"] >= m["filter_check_us_mean"] > 0
    assert m["filter_check_us_mean"] / 1e3 <= m["filter_step_ms_mean"]


def test_a_torchscript_controller_is_compiled_from_its_weights(params, tmp_path):
    import torch

    from pimpcs.deploy.filter_check import network_of
    from pimpcs.learn.model import export_torchscript

    m = _mlp(seed=1, push=-0.5).float()
    export_torchscript(m, str(tmp_path / "controller.pt"))
    ts = torch.jit.load(str(tmp_path / "controller.pt")).eval()

    class Loaded:  # as pimpcs.evaluation.benchmark's loaded controllers: the module as .model
        model = ts

        def __call__(self, s):
            with torch.inference_mode():
                return ts(torch.as_tensor(s, dtype=torch.float32)).double().numpy()

    rebuilt = network_of(Loaded())
    assert rebuilt is not None and network_of(lambda s: s) is None
    filt = SafetyFilter(Loaded(), params, MPCSettings(), P, SafetySettings(kind="filter"))
    y = _states(200, seed=3)
    u, ok, _ = filt.compiled(y)
    np.testing.assert_allclose(u, Loaded()(y), atol=1e-5)
    with torch.inference_mode():
        u64 = rebuilt(torch.as_tensor(y)).numpy()
    np.testing.assert_array_equal(ok, filt.check(y, u64))
