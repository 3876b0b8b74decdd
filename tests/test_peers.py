"""The peers (``pimpcs.peers``): their policies on pimpcs's control law, do-mpc's MPC against
pimpcs's expert, the adapters on tiny budgets, the command end to end and its refusals.

The tests of an adapter are skipped only where its package (the ``peers`` extra) is missing;
the control law, the box, the table and the refusals need neither peer.
"""

from __future__ import annotations

import importlib.util
import json
import pickle
import sys

import numpy as np
import pytest
import torch

from pimpcs.expert.mpc import NMPC, MPCSettings
from pimpcs.peers import common
from pimpcs.systems.planar_quadrotor import PlanarQuadrotor
from tests.cli import mlflow_runs, run_cli

P = PlanarQuadrotor()
EXPERT = MPCSettings().for_system(P)
TINY = [
    "start_states=random",
    "start_states.n=3",
    "sim.steps=100",
    "eval.test.n=3",
    "eval.val.n=2",
    "eval.timing_runs=1",
    "eval.plots=false",
    "eval.runtime_latency=false",  # no test here reads the runtimes' latencies (~3 s a run)
    "n_jobs=1",
    "scenario=[planar_quadrotor/nominal,planar_quadrotor/wind]",
    "expert.backend=interpreted",  # as tests/cli.py's TINY: no solver compiled per fresh cache
]


class Constant(torch.nn.Module):
    """A total-input policy: the same input everywhere."""

    def __init__(self, u) -> None:
        super().__init__()
        self.register_buffer("u", torch.tensor(u, dtype=torch.float32))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.u.expand(s.shape[0], -1)


# ---- the control law and the box (no peer needed) -------------------------------------------


def test_a_total_input_policy_is_exported_as_the_correction_that_yields_it(tmp_path) -> None:
    from pimpcs.evaluation.benchmark import load_controller

    u = [1.0, 2.0]
    s = np.random.default_rng(0).normal(size=(7, P.nx))
    check = common.export_folder(Constant(u), P, tmp_path / "c", s)
    assert check["max_abs_err"] < 1e-5
    loaded = load_controller(tmp_path / "c", P)  # what python -m pimpcs.benchmark loads
    u_c = loaded(s)
    # by hand: the plant's input u_e + K s + u_c is the policy's input
    assert np.allclose(P.u_e + s @ P.K.T + u_c, np.array(u)[None], atol=1e-5)
    assert json.loads((tmp_path / "c" / "system.json").read_text())["model"] == P.name


def test_scaled_clipped_is_the_box_scaling_and_the_input_limits() -> None:
    net = torch.nn.Identity()
    lo, hi = np.zeros(2), np.ones(2)
    m = common.ScaledClipped(net, [1.0, 2.0], [2.0, 4.0], [0.5, 0.5], [1.0, 1.0], lo, hi)
    y = m(torch.tensor([[1.0, 2.0], [2.0, 4.0], [-9.0, 50.0]])).numpy()
    # (s - shift) / range * 1 + 0.5, clipped to [0, 1]
    assert np.allclose(y, [[0.5, 0.5], [1.0, 1.0], [0.0, 1.0]])


def test_the_default_box_spans_the_starts_the_ood_starts_and_the_goal_within_the_ground() -> None:
    lo, hi = common.state_box(P, None, None)
    # start box x [-2.5, 2.5], y [3.5, 6.5]; OOD box x [-4, 4], y [2.5, 9], theta +-0.3,
    # velocities +-1, rate +-0.5; the pad from y = 0 (the ground, y >= 0)
    assert np.allclose(lo, [-4.0, 0.0, -0.3, -1.0, -1.0, -0.5])
    assert np.allclose(hi, [4.0, 9.0, 0.3, 1.0, 1.0, 0.5])
    lo, hi = common.state_box(P, (-1, -5, 0, 0, 0, 0), (1, 1, 1, 1, 1, 1))
    assert lo[1] == 0.0 and lo[0] == -1.0  # a given box is clipped to the constraints


# ---- refusals: exit 2 naming the key, nothing left behind -------------------------------------

BAD = [
    ("peer=bogus", ["peer", "bogus", "do_mpc", "neuromancer"]),
    ("peer=do_mpc peers.do_mpc.epochs=0", ["peers.do_mpc.epochs", "0", ">= 1"]),
    ("peer=do_mpc peers.do_mpc.act_fn=swish", ["peers.do_mpc.act_fn", "swish", "tanh"]),
    ("peer=neuromancer peers.neuromancer.lr=-1", ["peers.neuromancer.lr", "-1", "> 0"]),
    ("peer=neuromancer peers.neuromancer.hsizes=[8,0]", ["peers.neuromancer.hsizes", ">= 1"]),
    ("peer=do_mpc peers.box_low=[1,2]", ["peers.box_low", "6 finite numbers"]),
    (
        "peer=do_mpc peers.box_low=[0,0,0,0,0,0] peers.box_high=[1,1,1,1,1,0]",
        ["peers.box_low", "peers.box_high", "thetadot"],
    ),
    ("peer=do_mpc safety=filter", ["safety=filter", "safety=none"]),
    ("peer=do_mpc data=dagger", ["data=dagger", "data=plain"]),
    ("peer=do_mpc out_dir=full", ["out_dir", "full", "not empty"]),
    ("peer=do_mpc out_dir=afile", ["out_dir", "afile", "not a directory"]),
]


@pytest.mark.parametrize("override,expect", BAD, ids=[b[0] for b in BAD])
def test_the_command_refuses_bad_settings(tmp_path, override, expect, monkeypatch, capsys):
    """Exit 2, the key, the value and what is valid named, nothing left: the command's entry
    point in this process (``sys.argv`` set, tests/refusals.py; the end-to-end test below runs
    it as a process)."""
    from pimpcs.peers.app import main
    from tests.refusals import run_hydra

    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("keep")
    (tmp_path / "afile").write_text("not a directory")
    argv = [*TINY, *override.split(), "hydra.run.dir=run"]
    code, err = run_hydra(main, "pimpcs.peers", argv, tmp_path, monkeypatch, capsys)
    assert code == 2, (override, code, err[-2000:])
    for e in expect:
        assert e in err, (override, e, err[-2000:])
    assert "Traceback" not in err
    for left in ("mlflow.db", ".cache", "mlartifacts", "run/controller"):
        assert not (tmp_path / left).exists(), (override, left)
    assert [p.name for p in (tmp_path / "full").iterdir()] == ["x"]


def test_the_table_refuses_a_study_without_runs(tmp_path) -> None:
    from pimpcs.peers.table import main

    assert main(["--uri", f"sqlite:///{tmp_path}/none.db", "--study", "x"]) == 2
    assert not (tmp_path / "none.db").exists()


def test_the_table_gives_the_robust_recipe_its_own_column(tmp_path) -> None:
    """Three FINISHED runs of one study: No. 8 plain, No. 8 tagged recipe=robust (the robust
    recipe is No. 8 + DAgger) and a peer; each gets its own column, in the table's order."""
    import mlflow

    from pimpcs.peers.table import runs

    uri = f"sqlite:///{tmp_path}/t.db"
    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("pimpcs")
    for tags in ({"controller": "8"}, {"controller": "8", "recipe": "robust"},
                 {"controller": "do_mpc"}):  # fmt: skip
        r = client.create_run(exp, tags={"study": "s", **tags})
        client.set_terminated(r.info.run_id)
    got = [(r.data.tags.get("recipe"), r.data.tags["controller"]) for r in runs(uri, "s")]
    assert got == [("robust", "8"), (None, "do_mpc"), (None, "8")]


# ---- do-mpc ----------------------------------------------------------------------------------


def test_do_mpc_solves_the_experts_problem() -> None:
    pytest.importorskip("do_mpc")
    from pimpcs.peers import dompc

    c = dompc.mpc(P, EXPERT)
    ours = NMPC(P, EXPERT)
    for s0 in ([2.0, 6.0, 0, 0, 0, 0], [-1.0, 1.0, 0.1, 0.5, -1.0, 0.0], [0.3, 0.2, 0, 0, -0.5, 0]):
        s0 = np.array(s0)
        c.reset_history()
        c.x0 = s0.reshape(-1, 1)
        c.set_initial_guess()
        u = c.make_step(s0.reshape(-1, 1)).ravel()
        ours.reset()
        u_ours = P.u_e + P.K @ s0 + ours(s0[None])[0]
        # collocation (do-mpc) against one RK4 step per period (pimpcs): within 5 mN of 2.4 N
        assert np.allclose(u, u_ours, atol=5e-3), (s0, u, u_ours)


def _systems():
    from pimpcs.systems.cartpole import CartPole

    return [PlanarQuadrotor(), CartPole()]  # every adapter takes any System


@pytest.mark.parametrize("system", _systems(), ids=lambda x: x.name)
def test_do_mpc_end_to_end_on_a_tiny_budget(tmp_path, system) -> None:
    pytest.importorskip("do_mpc")
    from pimpcs.peers import dompc

    expert = MPCSettings().for_system(system)
    st = dompc.DoMPCSettings(n_samples=2, trajectory_length=3, epochs=1, n_neurons=8)
    box = common.state_box(system, None, None)
    tr = dompc.train_end_to_end(system, expert, st, box, tmp_path / "w", seed=0)
    assert tr.summary["peer/expert_solves"] == 2 * 3  # n_samples x trajectory_length, none failed
    # 3 hidden layers of 8: (nx*8 + 8) + 2 (8*8 + 8) + (8*nu + nu); the quadrotor: 56 + 144 + 18
    nx, nu = system.nx, system.nu
    assert tr.summary["model/n_parameters"] == (nx * 8 + 8) + 2 * (8 * 8 + 8) + (8 * nu + nu)
    assert len(tr.history) == 1
    s = np.random.default_rng(1).uniform(*box, size=(5, nx))
    check = common.export_folder(tr.policy, system, tmp_path / "c", s, tr.own)
    assert check["max_abs_err"] < 1e-4
    u = tr.own(s)
    assert (u >= system.u_lower - 1e-9).all() and (u <= system.u_upper + 1e-9).all()  # clipped


def test_do_mpc_trainer_reads_d_as_states_and_the_experts_total_inputs(tmp_path) -> None:
    pytest.importorskip("do_mpc")
    from pimpcs.expert.data import Dataset
    from pimpcs.peers import dompc

    rng = np.random.default_rng(2)
    n = 6
    s = rng.normal(size=(n, P.nx))
    u_c = rng.normal(size=(n, P.nu))
    traj, k = np.array([0, 0, 0, 1, 1, 1]), np.array([2, 0, 1, 0, 1, 2])
    d = Dataset(s, u_c, s, traj, k)
    path = dompc.write_dataset(d, P, tmp_path)
    with open(path, "rb") as fh:
        df = pickle.load(fh)
    x0 = torch.tensor(np.stack(df["x0"])).reshape(-1, P.nx).numpy()  # as the Trainer reads it
    u0 = torch.tensor(np.stack(df["u0"])).reshape(-1, P.nu).numpy()
    order = np.lexsort((k, traj))  # trajectory by trajectory, in time
    assert np.allclose(x0, s[order])
    assert np.allclose(u0, (P.u_e + s @ P.K.T + u_c)[order])
    st = dompc.DoMPCSettings(epochs=2, n_hidden_layers=1, n_neurons=4)
    tr = dompc.train_on_dataset(P, EXPERT, st, common.state_box(P, None, None), tmp_path, 0, d)
    assert tr.summary["peer/expert_solves"] == n and len(tr.history) == 2


def test_the_batched_fetch_gives_do_mpcs_trainer_the_same_batches_in_the_same_order(
    tmp_path,
) -> None:
    """do-mpc's own loaders (one row at a time) against :func:`dompc.batched_fetch`, on the same
    split seed: every batch of two epochs equal, and no device mode left on the process."""
    pytest.importorskip("do_mpc")
    from do_mpc.approximateMPC import Trainer
    from torch.overrides import _get_current_function_mode_stack

    from pimpcs.expert.data import Dataset
    from pimpcs.peers import dompc

    rng = np.random.default_rng(3)
    n = 57  # batches of 8: a short last batch
    s = rng.normal(size=(n, P.nx)) * 0.3
    d = Dataset(s, rng.normal(size=(n, P.nu)), s, np.arange(n), np.zeros(n, int))
    dompc.write_dataset(d, P, tmp_path)
    st = dompc.DoMPCSettings(batch_size=8, n_hidden_layers=1, n_neurons=3)
    box = common.state_box(P, None, None)
    a = dompc.approx_mpc(dompc.mpc(P, EXPERT, setup=False), st, box, seed=0)
    assert _get_current_function_mode_stack() == []  # ApproxMPC.setup's device mode undone
    # the seed draws the initial weights: the same seed the same, another seed others
    again, other = (dompc.approx_mpc(dompc.mpc(P, EXPERT, setup=False), st, box, seed=s)
                    for s in (0, 1))  # fmt: skip
    w = [list(x.net.parameters()) for x in (a, again, other)]
    assert all(torch.equal(p, q) for p, q in zip(w[0], w[1]))
    assert not any(torch.equal(p, q) for p, q in zip(w[0], w[2]))
    epochs = []
    for make in (Trainer, dompc.trainer):
        t = make(a)
        t.settings.dataset_name = dompc.DATASET
        t.settings.data_dir = str(tmp_path / "sampling")
        t.settings.results_dir = str(tmp_path / "training")  # its default: ./training
        t.settings.batch_size = st.batch_size
        t.settings.n_epochs = 2
        t.setup()
        t.generator.manual_seed(11)
        train, val, _ = t.load_data()
        epochs.append([[b for b in loader] for loader in (train, val, train, val)])
    original, batched = epochs
    assert [len(e) for e in original] == [6, 2, 6, 2]  # 46 training rows, 11 validation rows
    for e0, e1 in zip(original, batched):
        assert len(e0) == len(e1)
        for (x0, y0), (x1, y1) in zip(e0, e1):
            assert torch.equal(x0, x1) and torch.equal(y0, y1)
    assert not torch.equal(original[0][0][0], original[2][0][0])  # shuffled anew each epoch
    torch.set_default_device(None)  # Trainer.setup's, outside dompc._train


def test_do_mpc_like_for_like_is_pimpcs_network_on_u_c_with_its_step_budget(tmp_path) -> None:
    """Do-mpc's Trainer with pimpcs's network (312 parameters, sigmoid), the
    correction u_c as its target and a pimpcs run's step budget; exported on the control law."""
    pytest.importorskip("do_mpc")
    from pimpcs.expert.data import Dataset
    from pimpcs.peers import dompc

    st = dompc.like_settings(dompc.DoMPCSettings(), 81_900, 200, 1024)
    assert (st.n_hidden_layers, st.n_neurons, st.act_fn) == (3, 10, "sigmoid")
    # pimpcs: 200 epochs x 80 batches = 16,000 steps; the Trainer: 65,520 training rows in
    # batches of 1,000 = 66 steps an epoch, so 243 epochs (16,038 steps)
    assert st.epochs == 243
    rng = np.random.default_rng(5)
    n = 40
    s = rng.normal(size=(n, P.nx)) * 0.3
    u_c = rng.normal(size=(n, P.nu)) * 0.5
    d = Dataset(s, u_c, s, np.repeat(np.arange(4), 10), np.tile(np.arange(10), 4))
    box = common.state_box(P, None, None)
    tr = dompc.train_like_for_like(P, EXPERT, dompc.DoMPCSettings(batch_size=8), box,
                                   tmp_path, 0, d, epochs=2, batch_size=20)  # fmt: skip
    assert tr.summary["model/n_parameters"] == 312
    assert tr.summary["peer/budget_steps"] == 4 and tr.summary["peer/adam_steps"] >= 4
    with open(tmp_path / "sampling" / dompc.DATASET / f"data_{dompc.DATASET}_opt.pkl", "rb") as f:
        u0 = np.concatenate(list(pickle.load(f)["u0"]))
    assert np.allclose(np.sort(u0, 0), np.sort(u_c, 0))  # the target is u_c itself
    check = common.export_folder(tr.policy, P, tmp_path / "ctrl", s, tr.own)
    assert check["max_abs_err"] < 1e-4


# ---- NeuroMANCER -----------------------------------------------------------------------------


@pytest.mark.parametrize("system", _systems(), ids=lambda x: x.name)
def test_neuromancer_dpc_on_a_tiny_budget(tmp_path, system) -> None:
    if importlib.util.find_spec("neuromancer") is None:  # importorskip would load its plots
        pytest.skip("neuromancer (the peers extra) is not installed")
    from pimpcs.peers import dpc

    expert = MPCSettings().for_system(system)
    st = dpc.DPCSettings(n_samples=8, n_dev=4, nsteps=3, epochs=2, hsizes=(4,), batch_size=4)
    box = common.state_box(system, None, None)
    tr = dpc.train(system, expert, st, box, seed=0)
    assert tr.summary["peer/expert_solves"] == 0
    nx, nu = system.nx, system.nu  # one hidden layer of 4; the quadrotor: 28 + 10
    assert tr.summary["model/n_parameters"] == (nx * 4 + 4) + (4 * nu + nu)
    assert 1 <= len(tr.history) <= 2 and "dev_loss" in tr.history[0]
    s = np.random.default_rng(3).uniform(*box, size=(9, nx)) * 3  # also far outside the box
    u = tr.own(s)
    assert (u >= system.u_lower).all() and (u <= system.u_upper).all()  # MLP_bounds: in limits
    check = common.export_folder(tr.policy, system, tmp_path / "c", s, tr.own)
    assert check["max_abs_err"] < 1e-5


# ---- the command, end to end ------------------------------------------------------------------


@pytest.mark.slow
def test_the_command_trains_exports_benchmarks_and_logs_a_peer_run(tmp_path) -> None:
    pytest.importorskip("do_mpc")
    args = [
        *TINY,
        "peer=do_mpc",
        "peers.do_mpc.n_samples=2",
        "peers.do_mpc.trajectory_length=3",
        "peers.do_mpc.epochs=1",
        "+tracking.tags.study=t",
        "out_dir=ctrl",
    ]
    r = run_cli(args, tmp_path, "pimpcs.peers")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Scenario benchmark, test split" in r.stdout
    client, runs = mlflow_runs(tmp_path / "mlflow.db")
    assert len(runs) == 1
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.data.tags["peer"] == "do_mpc" and run.data.tags["controller"] == "do_mpc"
    m = run.data.metrics
    assert m["peer/expert_solves"] == 6 and m["peer/export_max_abs_err"] < 1e-4
    for k in ("nominal/success_rate", "wind/safe_lcb", "suite_success_rate", "train/wall_s"):
        assert k in m, k
    arts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"controller", "benchmark.json", "outcomes.json"} <= arts
    # the exported folder, measured by python -m pimpcs.benchmark: the run's numbers
    b = run_cli([*TINY, "controller_dir=ctrl", "out=b.json"], tmp_path, "pimpcs.benchmark")
    assert b.returncode == 0, b.stderr[-3000:]
    bench = json.loads((tmp_path / "b.json").read_text())
    for sc in ("nominal", "wind"):
        for k in ("success_rate", "safe_rate", "cost_ratio"):
            assert bench["scenarios"][sc][k] == pytest.approx(m[f"{sc}/{k}"], abs=1e-9), (sc, k)
    # and the table of the study
    from pimpcs.peers.table import table

    t = table(f"sqlite:///{tmp_path}/mlflow.db", "t")
    assert "| nominal | " in t and "do-mpc" in t and "| MPC |" in t


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))


def test_the_peers_verdicts_pair_the_seeds_on_each_scope() -> None:
    """Do_mpc_like - No. 1 tested like the report's verdicts, on the suite,
    its expert-solved part and beyond the expert, Holm over all, the family named."""
    from pimpcs.peers.verdicts import comparisons, markdown
    from tests.report_runs import paired_sweep

    df, outcomes = paired_sweep()
    df["controller"] = df.controller.replace({"2": "do_mpc_like"})
    for o in outcomes.values():
        o["expert_split"] = {"expert_solved": ["nominal"], "beyond_expert": ["wind"]}
    for col in ("suite_success_rate_expert_solved", "suite_success_rate_beyond_expert",
                "suite_safe_rate"):  # fmt: skip
        df[col] = 0.5
    comps = comparisons(df, outcomes, "s")
    assert [(c.treatment, c.control) for c in comps] == [("do_mpc_like", "1")] * 4
    assert [c.metric for c in comps] == ["suite_success_rate", "suite_safe_rate",
                                         "suite_success_rate_expert_solved",
                                         "suite_success_rate_beyond_expert"]  # fmt: skip
    assert all(c.family == "every peers comparison of study 's' (4 comparisons)" for c in comps)
    solved = comps[2]
    assert solved.effect == pytest.approx(0.2) and solved.n_seeds == 2
    table = markdown(df, comps)
    assert "1: 2 seeds" in table
    assert "| suite_success_rate do_mpc_like - no1 |" in table  # a peer by its own name
