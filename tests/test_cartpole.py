"""The second system end to end: the cart-pole through the run command and the benchmark, and
its physics against hand-derived expectations."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pimpcs.evaluation.baselines import LQRPolicy
from pimpcs.expert import MPCSettings
from pimpcs.simulation.metrics import safes, successes
from pimpcs.simulation.simulate import SimSettings, plant_step, simulate, zero_policy
from pimpcs.systems.base import constraint_values
from pimpcs.systems.cartpole import CartPole
from tests.cli import TINY, linear_controller, mlflow_runs, run_cli

P = CartPole()


def test_upright_is_an_equilibrium_and_a_tilt_falls_the_right_way() -> None:
    s = np.zeros(4)
    np.testing.assert_allclose(P.f(s, np.zeros(1)), 0.0, atol=1e-15)
    # small tilt, no force: thdd ~ g th / (l (4/3 - m / (M + m))) > 0 (it falls further) and the
    # cart recoils: xdd = -m l thdd / (M + m) < 0
    th = 1e-4
    d = P.f(np.array([0.0, th, 0.0, 0.0]), np.zeros(1))
    thdd = P.g * th / (P.l * (4 / 3 - P.m / (P.M + P.m)))
    np.testing.assert_allclose(d[3], thdd, rtol=1e-6)
    np.testing.assert_allclose(d[2], -P.m * P.l * thdd / (P.M + P.m), rtol=1e-6)
    # a force alone on the upright pole: the whole system accelerates at ~F / (M + m) ...
    d = P.f(s, np.array([1.0]))
    mt = P.M + P.m
    a = 1.0 / (P.l * (4 / 3 - P.m / mt))
    np.testing.assert_allclose(d[3], -a / mt, rtol=1e-12)
    np.testing.assert_allclose(d[2], 1.0 / mt + P.m * P.l * a / mt**2, rtol=1e-12)


def test_track_is_the_constraint_and_the_goal_is_upright_and_centred() -> None:
    s = np.array([[1.2, 0, 0, 0], [-1.0, 0, 0, 0], [0.05, 0.04, 0, 0], [0.05, 0.06, 0, 0]])
    np.testing.assert_allclose(constraint_values(s, P), [[-2.2, 0.2], [0, -2], [-1.05, -0.95],
                                                         [-1.05, -0.95]])  # fmt: skip
    assert P.in_goal(s).tolist() == [False, False, True, False]


def test_zero_force_drops_the_pole_and_control_is_lost() -> None:
    r = simulate(zero_policy(1), np.array([[0.0, 0.1, 0.0, 0.0]]), P, SimSettings(steps=60))
    assert P.lost(r.states[0, -1]) and not successes(r.states, P)[0]


def test_mpc_respects_the_track_where_the_lqr_does_not() -> None:
    """Leaning outwards near the end of the track: the pole can only be caught by moving
    further out; the constrained MPC stops short of the end, the LQR runs past it."""
    from pimpcs.expert import NMPC

    s0 = np.array([[0.7, 0.2, 0.0, 0.0]])
    mpc = MPCSettings(backend="interpreted").for_system(P)  # the constraint, not the backend
    sim = SimSettings(steps=120)
    r = simulate(NMPC(P, mpc), s0, P, sim)
    assert safes(r.states, P)[0] and successes(r.states, P)[0]
    assert r.states[0, :, 0].max() <= P.x_max
    lq = simulate(LQRPolicy(P, mpc.q, mpc.r), s0, P, sim)
    assert lq.states[0, :, 0].max() > P.x_max and not safes(lq.states, P)[0]
    # and the simulator integrates what the plant step says
    x1, _ = plant_step(s0, r.u_c[:, 0], P, sim.substeps)
    np.testing.assert_allclose(x1, r.states[:, 1], atol=1e-12)


@pytest.mark.slow
def test_cartpole_run_and_benchmark_through_the_command_line(tmp_path, monkeypatch, capsys):
    p = run_cli(["dynamics=cartpole", *TINY, "seed=3"], tmp_path)
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    client, runs = mlflow_runs(tmp_path / "mlflow.db")
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    m = runs[0].data.metrics
    for sc in ("nominal", "ood", "wind", "mismatch", "actuator_fault", "delay"):
        assert 0.0 <= m[f"{sc}/success_rate"] <= 1.0, sc
    art = client.download_artifacts(runs[0].info.run_id, "controller", str(tmp_path / "a"))
    sysj = json.loads((tmp_path / "a" / "controller" / "system.json").read_text())
    assert sysj["model"] == "cartpole" and sysj["nx"] == 4 and sysj["nu"] == 1
    # the benchmark on an LQR written as TorchScript equals the LQR baseline, row for row
    mpc = MPCSettings().for_system(P)
    lqr = LQRPolicy(P, mpc.q, mpc.r)
    d = tmp_path / "linear"
    d.mkdir()
    torch.jit.save(torch.jit.script(linear_controller(lqr.K, lqr.s_ref)), str(d / "controller.pt"))
    P.write_system_json(d / "system.json")
    suite = ["start_states=random", "start_states.n=3", "sim.steps=60"]
    suite += ["eval.test.n=4", "eval.val.n=2", "expert.backend=interpreted"]
    args = ["dynamics=cartpole", *suite, "n_jobs=1", "scenario=[cartpole/nominal,cartpole/wind]"]
    b = run_cli([*args, f"controller_dir={d}"], tmp_path, module="pimpcs.benchmark")
    assert b.returncode == 0, (b.stdout + b.stderr)[-3000:]
    res = json.loads((d / "benchmark.json").read_text())
    for name in ("nominal", "wind"):
        ours, base = res["scenarios"][name], res["baselines"]["lqr"][name]
        for k in ("success_rate", "safe_rate"):
            assert ours[k] == base[k], (name, k)
        np.testing.assert_allclose(ours["final_error"], base["final_error"], rtol=1e-3)
    # a cart-pole controller is refused by the quadrotor's benchmark, naming the system (the
    # command's entry point in this process: tests/refusals.py)
    from pimpcs.cli.commands import benchmark_main
    from tests.refusals import run_hydra

    argv = [*suite, "n_jobs=1", f"controller_dir={d}"]
    code, err = run_hydra(benchmark_main, "pimpcs.benchmark", argv, tmp_path, monkeypatch, capsys)
    assert code != 0 and "dynamics=cartpole" in err, err[-2000:]
    assert art
