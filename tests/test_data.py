import json
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from pimpcs.expert import MPCSettings
from pimpcs.expert.data import Dataset, InitialStateSet, expert_rollouts, export
from pimpcs.simulation.simulate import SimSettings, simulate
from pimpcs.systems.planar_quadrotor import QuadrotorParams
from pimpcs.util.cache import ArtifactCache

SIM = SimSettings(steps=40)
# the cache's and the data set's logic under test: CasADi's interpreter, not a generated solver
# compiled into each test's fresh cache (~8 s each; tests/test_expert_codegen.py tests that one)
MPC = MPCSettings(backend="interpreted")


def _s0():
    return InitialStateSet(kind="random", n=2, seed=3).for_system(QuadrotorParams()).states()


def test_cache_returns_identical_arrays(params, tmp_path, monkeypatch):
    cache = ArtifactCache(tmp_path)
    r1, d1, hit1 = expert_rollouts(cache, params, MPC, SIM, _s0(), n_jobs=1)
    # a hit loads and solves nothing: shown by an expert that fails if called, not by a clock
    with monkeypatch.context() as m:

        def no_solve(*a, **k):
            raise AssertionError("a cache hit ran the expert")

        m.setattr("pimpcs.expert.data.generate_rollouts", no_solve)
        r2, d2, hit2 = expert_rollouts(cache, params, MPC, SIM, _s0(), n_jobs=1)
    assert (hit1, hit2) == (False, True) and d1 == d2
    for name in ("states", "u_c", "solve_ok", "iterations"):
        np.testing.assert_array_equal(getattr(r1, name), getattr(r2, name))
    # a different setting is a different entry
    _, d3, hit3 = expert_rollouts(cache, params, replace(MPC, horizon=10), SIM, _s0(), n_jobs=1)
    assert not hit3 and d3 != d1


def test_dataset_tuples_are_consecutive_states(params, tmp_path):
    r, _, _ = expert_rollouts(ArtifactCache(tmp_path), params, MPC, SIM, _s0(), 1)
    d = Dataset.from_rollouts(r)
    assert len(d) == 2 * SIM.steps
    same = d.traj[1:] == d.traj[:-1]
    np.testing.assert_array_equal(d.s[1:][same], d.s_plus[:-1][same])
    np.testing.assert_array_equal(d.k[: SIM.steps], np.arange(SIM.steps))


def test_npz_and_system_json_round_trip(params, tmp_path):
    r, _, _ = expert_rollouts(ArtifactCache(tmp_path / "c"), params, MPC, SIM, _s0(), 1)
    d = Dataset.from_rollouts(r)
    npz, sj = export(d, params, tmp_path / "out")
    d2 = Dataset.load_npz(npz)
    for name in ("s", "u_c", "s_plus", "traj", "k"):
        np.testing.assert_array_equal(getattr(d, name), getattr(d2, name))
    with np.load(npz) as z:
        assert z["s"].shape == (len(d), 6) and z["u_c"].shape == (len(d), 2)
    sysd = json.loads(sj.read_text())
    assert np.allclose(sysd["K"], params.K) and sysd["dt_c"] == params.dt_c
    assert np.isclose(sysd["u_e"][0], params.m * params.g / 2)
    assert {"m", "L", "J", "g", "u_min"} <= sysd["params"].keys()
    assert sysd["params"]["m"] == params.m and sysd["params"]["u_min"] == params.u_min
    assert sysd["u_lower"] == [params.u_min] * 2 and sysd["u_upper"] == [params.u_max] * 2
    assert sysd["state"] == ["x", "y", "theta", "xdot", "ydot", "thetadot"]
    assert sysd["nx"] == 6 and sysd["nu"] == 2


def test_closed_loop_re_simulates_from_system_json_alone(params, tmp_path):
    """A user with only system.json (no pimpcs) reproduces the simulator: deserialize the
    vector field, apply the documented control law, hold it for dt_c with RK4 substeps."""
    import casadi as ca

    params.write_system_json(tmp_path / "system.json")
    sysd = json.loads((tmp_path / "system.json").read_text())
    F = ca.Function.deserialize(sysd["f_casadi"])
    nx, nu, nw, dt = sysd["nx"], sysd["nu"], len(sysd["disturbance"]), sysd["dt_c"]
    u_e, K = np.array(sysd["u_e"]), np.array(sysd["K"])
    inf = float("inf")
    lo = np.array([-inf if v is None else v for v in sysd["u_lower"]])
    hi = np.array([inf if v is None else v for v in sysd["u_upper"]])

    sim = SimSettings(steps=40, substeps=10)
    T = sim.steps
    k = np.arange(T)[:, None]
    u_c = np.stack([0.4 * np.sin(0.3 * k + [0.0, 1.0]), -0.3 * np.cos(0.2 * k + [0.5, 0.0])])
    u_c[0, 5:8] = [-4.0, 3.0]  # saturates one rotor at u_min while the other pushes
    u_c[1, 20:22] = [9.0, 9.0]  # both at u_max
    s0 = np.array([[1.0, 4.0, 0.1, 0.0, -0.5, 0.0], [-2.0, 6.0, -0.05, 0.3, 0.0, 0.2]])
    assert u_c.shape == (len(s0), T, nu) and s0.shape[1] == nx

    step = iter(range(T))

    def policy(s):
        return u_c[:, next(step)]

    ref = simulate(policy, s0, params, sim)

    def f(s, u):
        return np.array(F(s, u, np.zeros(nw))).reshape(nx)

    h = dt / sim.substeps
    for b in range(len(s0)):
        s = s0[b].copy()
        states, applied = [s.copy()], []
        for t in range(T):
            u = np.clip(u_e + K @ s + u_c[b, t], lo, hi)
            for _ in range(sim.substeps):
                k1 = f(s, u)
                k2 = f(s + 0.5 * h * k1, u)
                k3 = f(s + 0.5 * h * k2, u)
                k4 = f(s + h * k3, u)
                s = s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            states.append(s.copy())
            applied.append(u)
        np.testing.assert_allclose(np.array(states), ref.states[b], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.array(applied), ref.u[b], rtol=0, atol=1e-9)
    # the saturations were exercised
    assert (ref.u[0, 5:8] == params.u_min).any() and (ref.u[1, 20:22] == params.u_max).all()


def test_killed_producer_leaves_no_entry(tmp_path):
    started = tmp_path / "producing"  # written by produce(): the kill lands inside it
    code = (
        "import pathlib, time\n"
        "from pimpcs.util.cache import ArtifactCache\n"
        "def produce():\n"
        "    pathlib.Path(%r).touch()\n"
        "    time.sleep(300)\n"
        "ArtifactCache(%r).get_or_create('x', {'a': 1}, produce, None, None)\n"
    ) % (str(started), str(tmp_path / "cache"))
    p = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + 300
        while not started.exists() and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert started.exists(), f"the producer never started (exit code {p.poll()})"
    finally:
        p.kill()  # SIGKILL
        p.wait()
    assert p.returncode == -signal.SIGKILL  # killed inside produce(), not finished
    cache = ArtifactCache(tmp_path / "cache")
    val, _, hit = cache.get_or_create(
        "x",
        {"a": 1},
        lambda: 7,
        lambda v, d: (d / "v").write_text(str(v)),
        lambda d: int((d / "v").read_text()),
    )
    assert (val, hit) == (7, False)


def test_failing_producer_leaves_no_entry(tmp_path):
    cache = ArtifactCache(tmp_path)

    def boom(v, d):
        (d / "partial").write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        cache.get_or_create("x", {"a": 1}, lambda: 1, boom, lambda d: None)
    assert not any((tmp_path / "x").glob("*/_complete"))
    assert not [p for p in (tmp_path / "x").iterdir() if p.is_dir()]


@pytest.mark.slow
def test_export_cli(tmp_path):
    out = tmp_path / "export"
    cmd = [
        sys.executable,
        "-m",
        "pimpcs.data",
        f"export_dir={out}",
        "start_states=random",
        "start_states.n=2",
        "sim.steps=20",
        f"cache_dir={tmp_path / 'cache'}",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    subprocess.run(cmd, check=True, cwd=tmp_path, capture_output=True)
    d = Dataset.load_npz(out / "dataset.npz")
    assert len(d) == 40
    assert json.loads((out / "system.json").read_text())["model"] == "planar_quadrotor"
    # the default expert (backend auto, a compiler here): its generated solver, in the cache
    assert len(list((tmp_path / "cache" / "expert_solvers").glob("*/pimpcs_mpc.so"))) == 1


def test_episodes_side_by_side_equal_episodes_alone(params):
    """A worker simulates its chunk of episodes side by side (one MPC each): every episode's
    states and labels equal those of the episode simulated alone (to the rounding of the batched
    plant, ~1e-13) and so do its solver flags, under a
    perturbed plant, sensor noise and delay (an episode crashing early stops its solves) and
    with DART's noise on the executed correction."""
    from pimpcs.expert.data import generate_rollouts
    from pimpcs.simulation.scenarios import Scenario, draw_starts

    sim = SimSettings(steps=60)
    sc = Scenario(
        name="mix", low=(-2.5, 3.0, 0, 0, 0, 0), high=(2.5, 6.5, 0, 0, 0, 0), seed=3,
        noise_std=(0.02,) * 6, delay=2, wind=(0.3, 0.0),
    )  # fmt: skip
    s0, real = draw_starts(sc, 6, [1, 2], sim.steps, params)
    kw = dict(n_jobs=1, real=real, dart_std=(0.3, 0.3), dart_seed=4)
    alone = generate_rollouts(params, MPCSettings(), sim, s0, chunk=1, **kw)
    together = generate_rollouts(params, MPCSettings(), sim, s0, chunk=4, **kw)
    for f in ("states", "u_c", "u"):
        np.testing.assert_allclose(getattr(together, f), getattr(alone, f), rtol=0, atol=1e-9)
    for f in ("solve_ok", "fallback"):
        np.testing.assert_array_equal(getattr(together, f), getattr(alone, f), err_msg=f)
    assert not np.array_equal(alone.u_c[0], alone.u_c[1])
