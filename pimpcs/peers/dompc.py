"""do-mpc's approximate MPC (``do_mpc.approximateMPC``, do-mpc 5.1) on a pimpcs plant.

Two variants, both used as do-mpc's documentation shows (model -> MPC -> ``ApproxMPC`` ->
``AMPCSampler`` -> ``Trainer``):

- ``do_mpc`` (:func:`train_end_to_end`): do-mpc's own MPC of the plant, its closed-loop sampler
  (``n_samples`` starts drawn uniformly from the state box, ``trajectory_length`` MPC steps
  each on do-mpc's simulator), its ``Trainer`` (MSE on box-scaled inputs, Adam, a random 80/20
  split) and ``ApproxMPC`` (the network, scaled and clipped to the input limits);
- ``do_mpc_on_d`` (:func:`train_on_dataset`): the same ``Trainer`` and ``ApproxMPC`` on pimpcs's
  data set D (the states and the expert's inputs ``u_e + K s + u_c``), written in the format
  do-mpc's sampler writes (``data_<name>_opt.pkl``: one row per trajectory, ``x0`` its states,
  ``u0`` its inputs).

The MPC is the expert's problem written in do-mpc: the same horizon, period, stage cost
``s'Qs + u_c'R u_c`` with ``u_c = u - u_e - K s``, terminal cost (the expert's LQR
cost-to-go), input limits and state constraints tightened by ``expert.constraint_margin``; the
prediction model is the system's ODE, discretised by do-mpc's default (orthogonal collocation)
and solved by IPOPT (do-mpc's default) where pimpcs's expert takes one RK4 step per period.
Without ``set_rterm`` the network's input is the state alone (with it, do-mpc adds the last
input). do-mpc needs finite bounds on every state to sample and to scale: ``ApproxMPC`` and
``AMPCSampler`` are given the state box (:func:`pimpcs.peers.common.state_box`) through their
``settings.lbx`` / ``settings.ubx``, the MPC keeps only the system's own constraints.
"""

from __future__ import annotations

import contextlib
import io
import logging
import pickle
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import torch

from pimpcs.expert.mpc import MPCSettings, terminal_weight
from pimpcs.peers.common import ScaledClipped, Trained, n_parameters
from pimpcs.systems.base import System
from pimpcs.util.schema import setting, validate

log = logging.getLogger(__name__)
DATASET = "pimpcs"  # do-mpc's dataset_name: the folder and file names of its samples


@dataclass(frozen=True)
class DoMPCSettings:
    """``peers.do_mpc``: do-mpc's sampler, network and trainer (defaults: do-mpc's, but the
    budget of samples and epochs)."""

    n_samples: int = setting(50, ge=1)  # closed-loop starts the sampler draws (do_mpc only)
    trajectory_length: int = setting(60, ge=1)  # MPC steps per start (do_mpc only)
    n_hidden_layers: int = setting(3, ge=0)  # ApproxMPC's network (do-mpc default 3)
    n_neurons: int = setting(50, ge=1)  # neurons per hidden layer (do-mpc default 50)
    act_fn: str = setting("tanh", choices=("tanh", "relu", "leaky_relu", "sigmoid"))
    epochs: int = setting(200, ge=1)  # Trainer n_epochs
    batch_size: int = setting(1000, ge=1)  # Trainer default 1000
    learning_rate: float = setting(1e-3, gt=0)  # Trainer default 1e-3
    val: float = setting(0.2, gt=0, lt=1)  # Trainer's validation fraction (default 0.2)
    scheduler: bool = True  # Trainer scheduler_flag: ReduceLROnPlateau on the validation loss

    def __post_init__(self) -> None:
        validate(self, "peers.do_mpc")


def model(system: System) -> Any:
    """The plant as a do-mpc continuous model: state ``s`` (nx), input ``u`` (nu, total)."""
    # pandas is imported where used: a command's config check and --help run without it; do_mpc
    # comes from the peers extra, which may be missing (docs/development.md, Imports)
    import do_mpc

    m = do_mpc.model.Model("continuous", "SX")
    s = m.set_variable("_x", "s", shape=(system.nx, 1))
    u = m.set_variable("_u", "u", shape=(system.nu, 1))
    m.set_rhs("s", system.f(s, u))
    m.setup()
    return m


def mpc(system: System, st: MPCSettings, setup: bool = True) -> Any:
    """The expert's problem as a do-mpc MPC (see the module's docstring)."""
    import do_mpc

    m = model(system)
    c = do_mpc.controller.MPC(m)
    c.settings.n_horizon = st.horizon
    c.settings.t_step = system.dt_c
    c.settings.store_full_solution = False
    c.settings.supress_ipopt_output()
    s, u = m.x["s"], m.u["u"]
    u_c = u - (ca.DM(system.u_e) + ca.DM(system.K) @ s)
    Q, R = ca.DM(np.diag(st.q)), ca.DM(np.diag(st.r))
    Pf = ca.DM(terminal_weight(system, st) if st.terminal_lqr else np.diag(st.q))
    c.set_objective(mterm=ca.bilin(Pf, s, s), lterm=ca.bilin(Q, s, s) + ca.bilin(R, u_c, u_c))
    c.bounds["lower", "_u", "u"] = system.u_lower
    c.bounds["upper", "_u", "u"] = system.u_upper
    if st.state_constraints:
        lo, hi = system.state_lower, system.state_upper
        c.bounds["lower", "_x", "s"] = np.where(np.isfinite(lo), lo + st.constraint_margin, -np.inf)
        c.bounds["upper", "_x", "s"] = np.where(np.isfinite(hi), hi - st.constraint_margin, np.inf)
    if setup:
        c.setup()
    return c


def approx_mpc(
    c: Any,
    st: DoMPCSettings,
    box: tuple[np.ndarray, np.ndarray],
    out_box: tuple[np.ndarray, np.ndarray] | None = None,
    *,
    seed: int,
) -> Any:
    """do-mpc's ``ApproxMPC`` of MPC ``c``, scaled on the state ``box`` (on the CPU); its
    output scaled and clipped on ``out_box`` where given (default: the MPC's input limits);
    its initial weights drawn from torch's generator seeded with ``seed`` (do-mpc draws them
    in ``setup`` from the global generator)."""
    from do_mpc.approximateMPC import ApproxMPC

    a = ApproxMPC(c)
    a.settings.n_hidden_layers = st.n_hidden_layers
    a.settings.n_neurons = st.n_neurons
    a.settings.act_fn = st.act_fn
    a.settings.device = "cpu"
    a.settings.lbx = torch.tensor(box[0].reshape(-1, 1))
    a.settings.ubx = torch.tensor(box[1].reshape(-1, 1))
    if out_box is not None:
        a.settings.lbu = torch.tensor(np.asarray(out_box[0], float).reshape(-1, 1))
        a.settings.ubu = torch.tensor(np.asarray(out_box[1], float).reshape(-1, 1))
    torch.manual_seed(seed)
    with contextlib.redirect_stdout(io.StringIO()):  # setup prints the network
        a.setup()
    _cpu_without_device_mode()
    return a


def _cpu_without_device_mode() -> None:
    """Undo the ``torch.set_default_device("cpu")`` that ``ApproxMPC.setup`` and
    ``Trainer.setup`` make: on the CPU it changes no tensor, but its mode intercepts every torch
    call of the process in Python (half the Trainer's step time, and the evaluation's after it)."""
    torch.set_default_device(None)


def policy_of(a: Any, system: System) -> ScaledClipped:
    """``ApproxMPC.make_step`` (scale, network, rescale, clip) as a batch torch module."""
    return ScaledClipped(
        a.net,
        a.x_shift.numpy(),
        a.x_range.numpy(),
        a.y_shift.numpy(),
        a.y_range.numpy(),
        system.u_lower,
        system.u_upper,
    )


def own_forward(a: Any):
    """The peer's own command: ``ApproxMPC.make_step`` state by state."""

    def forward(s: np.ndarray) -> np.ndarray:
        return np.stack([a.make_step(np.asarray(x, float)).ravel() for x in s])

    return forward


class _Rows(torch.utils.data.TensorDataset):
    """A ``TensorDataset`` that hands torch's ``DataLoader`` a batch's rows in one indexing
    (``__getitems__``) where the default fetch indexes and stacks them one by one."""

    def __getitems__(self, rows: list[int]) -> list[tuple[torch.Tensor, ...]]:
        i = torch.as_tensor(rows)
        return [tuple(t[i] for t in self.tensors)]


def _one_batch(batch: list[tuple[torch.Tensor, ...]]) -> tuple[torch.Tensor, ...]:
    return batch[0]


def batched_fetch(loader: torch.utils.data.DataLoader) -> torch.utils.data.DataLoader:
    """``loader`` (do-mpc's: a ``DataLoader`` over a ``random_split`` ``Subset`` of a
    ``TensorDataset``) fetching each batch's rows at once. Its sampler, shuffling and random
    generator are untouched, so it yields the same batches in the same order (the default
    collate stacks the same rows; tests/test_peers.py compares them batch by batch). With
    :func:`_cpu_without_device_mode` it makes the Trainer's epoch on D about 7 times faster
    (``benchmarks/bench_dompc_trainer.py``)."""
    subset = loader.dataset
    subset.dataset = _Rows(*subset.dataset.tensors)
    loader.collate_fn = _one_batch  # read by each new iterator's fetcher
    return loader


def trainer(a: Any) -> Any:
    """do-mpc's ``Trainer`` of ``a`` with its data loaders on :func:`batched_fetch`."""
    from do_mpc.approximateMPC import Trainer

    class BatchedTrainer(Trainer):
        def load_data(self):  # do-mpc's: the split, the loaders and the optimizer
            train, val, optimizer = super().load_data()
            return batched_fetch(train), batched_fetch(val), optimizer

    return BatchedTrainer(a)


def _train(a: Any, st: DoMPCSettings, work: Path, seed: int) -> tuple[list[dict], float]:
    """do-mpc's ``Trainer`` on ``work/sampling/<DATASET>/data_<DATASET>_opt.pkl`` (its rows
    fetched a batch at once: :func:`batched_fetch`)."""
    torch.manual_seed(seed)
    t = trainer(a)
    t.settings.dataset_name = DATASET
    t.settings.data_dir = str(work / "sampling")
    t.settings.results_dir = str(work / "training")
    t.settings.n_epochs = st.epochs
    t.settings.batch_size = st.batch_size
    t.settings.learning_rate = st.learning_rate
    t.settings.val = st.val
    t.settings.scheduler_flag = st.scheduler
    t.settings.print_frequency = max(1, st.epochs // 10)
    t.setup()
    _cpu_without_device_mode()
    t.generator.manual_seed(seed)  # its random split and shuffling
    t0 = time.perf_counter()
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        t.default_training()
    wall = time.perf_counter() - t0
    h = t.history
    keys = [k for k in ("train_loss", "val_loss", "lr") if k in h]
    history = [{k: float(h[k][i]) for k in keys} for i in range(len(h["epoch"]))]
    log.info("do-mpc Trainer: %d epochs in %.1f s, %s", len(history), wall, history[-1])
    return history, wall


def _summary(a: Any, history: list[dict], wall: float, solves: int) -> dict:
    return {
        "train/wall_s": wall,
        "peer/expert_solves": float(solves),
        "model/n_parameters": float(n_parameters(a.net)),
        "train/epochs": float(len(history)),
        "peer/final_train_loss": history[-1]["train_loss"],
        "peer/final_val_loss": history[-1].get("val_loss", float("nan")),
    }


def train_end_to_end(
    system: System,
    expert: MPCSettings,
    st: DoMPCSettings,
    box: tuple[np.ndarray, np.ndarray],
    work: Path,
    seed: int,
) -> Trained:
    """``peer=do_mpc``: do-mpc's MPC, sampler, trainer and approximate MPC."""
    from do_mpc.approximateMPC import AMPCSampler

    c = mpc(system, expert)
    a = approx_mpc(c, st, box, seed=seed)
    smp = AMPCSampler(c)
    smp.settings.closed_loop_flag = True
    smp.settings.trajectory_length = st.trajectory_length
    smp.settings.n_samples = st.n_samples
    smp.settings.dataset_name = DATASET
    smp.settings.data_dir = str(work / "sampling")
    smp.settings.lbx = box[0].reshape(-1, 1)
    smp.settings.ubx = box[1].reshape(-1, 1)
    smp.setup()
    np.random.seed(seed)  # the sampler draws its plan with numpy's global generator
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        smp.default_sampling()
    sample_s = time.perf_counter() - t0
    folder = work / "sampling" / DATASET
    with open(folder / f"data_{DATASET}_all.pkl", "rb") as fh:
        every = pickle.load(fh)
    # one MPC solve per recorded step, and the failed one that ends a failed sample
    steps = [len(np.atleast_2d(x)) for x in every["x0"]]
    failed = int((~every["status"].astype(bool)).sum())
    solves = int(sum(steps)) + failed
    log.info(
        "do-mpc sampler: %d closed-loop samples (%d failed), %d MPC solves in %.1f s",
        len(every),
        failed,
        solves,
        sample_s,
    )
    if failed == len(every):
        raise ValueError(
            f"do-mpc's sampler: every one of the {len(every)} samples ended with a failed MPC "
            f"solve; nothing to train on"
        )
    history, wall = _train(a, st, work, seed)
    summary = _summary(a, history, wall, solves)
    summary |= {
        "peer/sample_wall_s": sample_s,
        "peer/sampler_samples": float(len(every)),
        "peer/sampler_failed": float(failed),
    }
    return Trained(policy_of(a, system).eval(), own_forward(a), summary, history)


def write_dataset(d: Any, system: System, work: Path, correction: bool = False) -> Path:
    """pimpcs's D in the file do-mpc's ``Trainer`` reads: one row per trajectory, its states
    (``x0``) and the expert's total inputs (``u0 = u_e + K s + u_c``; ``correction``: the
    correction ``u_c`` itself, pimpcs's target)."""
    import pandas as pd

    folder = work / "sampling" / DATASET
    folder.mkdir(parents=True, exist_ok=True)
    u = d.u_c if correction else system.u_e + d.s @ system.K.T + d.u_c
    rows = []
    for tr in np.unique(d.traj):
        i = np.flatnonzero(d.traj == tr)
        i = i[np.argsort(d.k[i])]
        rows.append({"x0": d.s[i], "u0": u[i], "status": True})
    lengths = {len(r["x0"]) for r in rows}
    if len(lengths) > 1:  # the Trainer stacks the rows into one array: equal lengths only
        rows = [
            {"x0": r["x0"][j : j + 1], "u0": r["u0"][j : j + 1], "status": True}
            for r in rows
            for j in range(len(r["x0"]))
        ]
    path = folder / f"data_{DATASET}_opt.pkl"
    pd.DataFrame(rows).to_pickle(path)
    return path


def train_on_dataset(
    system: System,
    expert: MPCSettings,
    st: DoMPCSettings,
    box: tuple[np.ndarray, np.ndarray],
    work: Path,
    seed: int,
    d: Any,
) -> Trained:
    """``peer=do_mpc_on_d``: do-mpc's ``Trainer`` and ``ApproxMPC`` on pimpcs's D (``d``)."""
    c = mpc(system, expert, setup=False)  # ApproxMPC reads its sizes and bounds only
    a = approx_mpc(c, st, box, seed=seed)
    write_dataset(d, system, work)
    history, wall = _train(a, st, work, seed)
    solves = len(d)  # the expert's solves that made D
    summary = _summary(a, history, wall, solves)
    return Trained(policy_of(a, system).eval(), own_forward(a), summary, history)


# pimpcs's network (conf/model/mlp.yaml: 6-10-10-10-2, sigmoid, 312 parameters on the default plant)
LIKE_NETWORK = {"n_hidden_layers": 3, "n_neurons": 10, "act_fn": "sigmoid"}


class OnCorrection(torch.nn.Module):
    """``sat(u_e + K s + c(s))``: a correction network on pimpcs's control law, as the total
    input a peer's policy returns."""

    def __init__(self, correction: torch.nn.Module, system: System) -> None:
        super().__init__()
        self.correction = correction
        self.register_buffer("u_e", torch.as_tensor(system.u_e, dtype=torch.float32))
        self.register_buffer("K_T", torch.as_tensor(system.K.T.copy(), dtype=torch.float32))
        self.register_buffer("lo", torch.as_tensor(system.u_lower, dtype=torch.float32))
        self.register_buffer("hi", torch.as_tensor(system.u_upper, dtype=torch.float32))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        u = self.u_e + s @ self.K_T + self.correction(s)
        return torch.minimum(torch.maximum(u, self.lo), self.hi)


def like_settings(st: DoMPCSettings, n_rows: int, epochs: int, batch_size: int) -> DoMPCSettings:
    """``st`` with pimpcs's network and pimpcs's step budget: ``epochs`` x ceil(``n_rows`` /
    ``batch_size``) Adam steps (a pimpcs run's), met by the Trainer's epochs over its training
    share of the rows in batches of its own ``batch_size`` (rounded up to whole epochs);
    do-mpc's learning rate, validation split and scheduler stay its own."""
    budget = epochs * -(-n_rows // batch_size)
    per_epoch = -(-int(round(n_rows * (1 - st.val))) // st.batch_size)
    return replace(st, **LIKE_NETWORK, epochs=max(1, -(-budget // per_epoch)))


def train_like_for_like(
    system: System,
    expert: MPCSettings,
    st: DoMPCSettings,
    box: tuple[np.ndarray, np.ndarray],
    work: Path,
    seed: int,
    d: Any,
    epochs: int,
    batch_size: int,
) -> Trained:
    """``peer=do_mpc_like``: do-mpc's ``Trainer`` on D with pimpcs's network, the correction
    ``u_c`` as its target (scaled and clipped on D's range of ``u_c``, widened by a tenth) and
    the step budget of a pimpcs run of ``epochs`` at ``batch_size`` (:func:`like_settings`)."""
    st = like_settings(st, len(d), epochs, batch_size)
    c = mpc(system, expert, setup=False)
    lo, hi = d.u_c.min(0), d.u_c.max(0)
    pad = 0.1 * np.maximum(hi - lo, 1e-6)
    a = approx_mpc(c, st, box, (lo - pad, hi + pad), seed=seed)
    write_dataset(d, system, work, correction=True)
    history, wall = _train(a, st, work, seed)
    summary = _summary(a, history, wall, len(d))
    steps = len(history) * -(-int(round(len(d) * (1 - st.val))) // st.batch_size)
    summary |= {"peer/adam_steps": float(steps), "peer/budget_steps": float(
        epochs * -(-len(d) // batch_size))}  # fmt: skip
    net = ScaledClipped(a.net, a.x_shift.numpy(), a.x_range.numpy(), a.y_shift.numpy(),
                        a.y_range.numpy(), lo - pad, hi + pad)  # fmt: skip
    policy = OnCorrection(net, system).eval()
    lo_u, hi_u = system.u_lower, system.u_upper

    def own(s: np.ndarray) -> np.ndarray:  # ApproxMPC.make_step on the control law
        u_c = own_forward(a)(s)
        return np.clip(system.u_e + s @ system.K.T + u_c, lo_u, hi_u)

    settings = {"network": LIKE_NETWORK, "epochs": st.epochs, "output": "u_c"}
    return Trained(policy, own, summary, history, settings)
