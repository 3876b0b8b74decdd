"""NeuroMANCER's differentiable predictive control (DPC, neuromancer 1.5) on a pimpcs plant.

Built as NeuroMANCER's DPC tutorials build it: a policy ``Node`` (``blocks.MLP_bounds``: an MLP
whose sigmoid-scaled output stays within the input limits) and a model ``Node`` closed in a
``System`` rolled out for ``nsteps`` periods from initial states in a ``DictDataset``; the loss
is a ``PenaltyLoss`` of objectives and constraints written with ``variable``; a ``Problem``
trained by NeuroMANCER's ``Trainer`` (Adam, early stopping on a dev set of starts, the best
model kept). No expert: the gradient flows through the rollouts of the model.

What it is given is what pimpcs's expert has: the nominal model (the system's ODE, one RK4 step
per period, as the expert predicts), the input limits (by ``MLP_bounds``), the state
constraints tightened by ``expert.constraint_margin`` (a penalty ``constraint_weight`` on their
violation at every step) and the expert's cost (stage ``s'Qs + u_c'R u_c`` with
``u_c = u - u_e - K s``, the expert's LQR cost-to-go on the last state). Its training starts are
drawn uniformly from the state box (:func:`pimpcs.peers.common.state_box`); the budget is
``n_samples`` starts x ``nsteps`` periods x ``epochs``.
"""

from __future__ import annotations

import logging
import sys
import time
import types
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from pimpcs.expert.mpc import MPCSettings, terminal_weight
from pimpcs.peers.common import Trained, n_parameters
from pimpcs.systems.base import System, constraint_values, rk4
from pimpcs.util import interrupts
from pimpcs.util.schema import setting, validate

log = logging.getLogger(__name__)
ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh, "gelu": nn.GELU}


@dataclass(frozen=True)
class DPCSettings:
    """``peers.neuromancer``: the policy, the rollouts and the training budget."""

    n_samples: int = setting(500, ge=1)  # training starts drawn from the state box
    n_dev: int = setting(100, ge=1)  # dev starts (early stopping, the best model kept)
    nsteps: int = setting(40, ge=1)  # rollout length in periods
    hsizes: tuple[int, ...] = setting((32, 32), ge=1)  # MLP_bounds hidden layers
    activation: str = setting("relu", choices=tuple(ACTIVATIONS))
    epochs: int = setting(20, ge=1)
    batch_size: int = setting(100, ge=1)
    lr: float = setting(1e-3, gt=0)  # Adam
    patience: int = setting(20, ge=1)  # epochs without a better dev loss before stopping
    warmup: int = setting(10, ge=0)  # epochs before early stopping may act
    constraint_weight: float = setting(100.0, ge=0)  # penalty on the tightened state constraints
    cost_scale: float = setting(0.1, gt=0)  # the expert's cost times this, as the objective

    def __post_init__(self) -> None:
        validate(self, "peers.neuromancer")


class _Step(nn.Module):
    """The nominal model: one RK4 step of the system's ODE over the control period."""

    def __init__(self, system: System) -> None:
        super().__init__()
        self.system = system

    def forward(self, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return rk4(s, u, self.system, self.system.dt_c)


class _Stage(nn.Module):
    """Per step: the expert's stage cost and the tightened constraint values (``<= 0`` holds)."""

    def __init__(self, system: System, st: MPCSettings) -> None:
        super().__init__()
        self.system, self.margin = system, st.constraint_margin
        self.register_buffer("q", torch.tensor(st.q, dtype=torch.float32))
        self.register_buffer("r", torch.tensor(st.r, dtype=torch.float32))
        self.register_buffer("u_e", torch.as_tensor(system.u_e, dtype=torch.float32))
        self.register_buffer("K_T", torch.as_tensor(system.K.T.copy(), dtype=torch.float32))

    def forward(self, s: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u_c = u - self.u_e - s @ self.K_T
        cost = (self.q * s * s).sum(-1, keepdim=True) + (self.r * u_c * u_c).sum(-1, keepdim=True)
        g = constraint_values(s, self.system) + self.margin
        return cost, g


class _NotLoaded(types.ModuleType):
    """Stands in for ``neuromancer.plot``: each name asked of it is an error that says why."""

    def __getattr__(self, name: str) -> Any:
        raise AttributeError(
            f"neuromancer.plot.{name}: pimpcs imports neuromancer without its plot module "
            f"(pimpcs.peers.dpc.import_without_plots); import neuromancer before pimpcs's DPC "
            f"runs to have it"
        )


def import_without_plots() -> None:
    """Import ``neuromancer`` without ``neuromancer.plot``, which its package ``__init__``
    imports and nothing pimpcs calls uses: the plot module imports ``pyts``, whose numba
    functions are compiled eagerly (explicit signatures, no cache) on every import, 30-90 s on
    a 2-core machine. Where neuromancer is already imported, nothing changes."""
    if "neuromancer" in sys.modules:
        return
    sys.modules.setdefault("neuromancer.plot", _NotLoaded("neuromancer.plot"))
    import neuromancer  # noqa: F401


def _starts(box: tuple[np.ndarray, np.ndarray], n: int, rng: np.random.Generator) -> torch.Tensor:
    return torch.tensor(rng.uniform(box[0], box[1], size=(n, 1, len(box[0]))), dtype=torch.float32)


def _policy(system: System, st: DPCSettings) -> tuple[nn.Module, Any]:
    """The policy network (``blocks.MLP_bounds``: its output within the input limits) and the
    ``Node`` that calls it on ``x``."""
    # neuromancer comes from the peers extra, which may be missing (docs/development.md, Imports)
    from neuromancer.modules import blocks
    from neuromancer.system import Node

    net = blocks.MLP_bounds(
        insize=system.nx,
        outsize=system.nu,
        hsizes=list(st.hsizes),
        nonlin=ACTIVATIONS[st.activation],
        min=torch.as_tensor(system.u_lower, dtype=torch.float32),
        max=torch.as_tensor(system.u_upper, dtype=torch.float32),
    )
    return net, Node(net, ["x"], ["u"], name="policy")


def _problem(system: System, expert: MPCSettings, st: DPCSettings, policy: Any) -> Any:
    """The DPC ``Problem``: the policy, the stage and the nominal model closed in a ``System``
    over ``st.nsteps`` periods; the expert's stage and terminal cost (x ``st.cost_scale``) as
    objectives and the tightened state constraints as a penalty."""
    from neuromancer.constraint import variable
    from neuromancer.loss import PenaltyLoss
    from neuromancer.problem import Problem
    from neuromancer.system import Node
    from neuromancer.system import System as Loop

    stage = Node(_Stage(system, expert), ["x", "u"], ["cost", "g"], name="stage")
    model = Node(_Step(system), ["x", "u"], ["x"], name="model")
    loop = Loop([policy, stage, model], nsteps=st.nsteps, name="closed_loop")

    x, cost, g = variable("x"), variable("cost"), variable("g")
    Pf = torch.tensor(terminal_weight(system, expert) if expert.terminal_lqr else np.diag(expert.q))
    Pf = Pf.float()
    terminal = variable([x], lambda xs: ((xs[:, -1] @ Pf) * xs[:, -1]).sum(-1), "terminal")
    objectives = [
        cost.minimize(weight=st.cost_scale, name="stage_cost"),
        terminal.minimize(weight=st.cost_scale / st.nsteps, name="terminal_cost"),
    ]
    constraints = [st.constraint_weight * (g <= 0.0)] if st.constraint_weight > 0 else []
    return Problem([loop], PenaltyLoss(objectives, constraints))


def _loader(
    box: tuple[np.ndarray, np.ndarray], n: int, name: str, shuffle: bool, st: DPCSettings,
    rng: np.random.Generator, seed: int,
) -> Any:  # fmt: skip
    """``n`` starts drawn uniformly from ``box`` as NeuroMANCER's ``DictDataset`` in batches."""
    from neuromancer.dataset import DictDataset

    data = DictDataset({"x": _starts(box, n, rng)}, name=name)
    return torch.utils.data.DataLoader(
        data,
        batch_size=st.batch_size,
        collate_fn=data.collate_fn,
        shuffle=shuffle,
        generator=torch.Generator().manual_seed(seed),
    )


def _summary(wall: float, net: nn.Module, history: list[dict[str, float]]) -> dict[str, float]:
    """The trained peer's run metrics: wall time, size, epochs and the last epoch's losses."""
    last = history[-1] if history else {}
    return {
        "train/wall_s": wall,
        "peer/expert_solves": 0.0,
        "model/n_parameters": float(n_parameters(net)),
        "train/epochs": float(len(history)),
        "peer/final_train_loss": last.get("train_loss", float("nan")),
        "peer/final_val_loss": last.get("dev_loss", float("nan")),
    }


def train(
    system: System,
    expert: MPCSettings,
    st: DPCSettings,
    box: tuple[np.ndarray, np.ndarray],
    seed: int,
) -> Trained:
    """``peer=neuromancer``: a DPC policy trained with NeuroMANCER's API."""
    import_without_plots()
    from neuromancer.callbacks import Callback
    from neuromancer.trainer import Trainer

    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 27])
    net, policy = _policy(system, st)
    problem = _problem(system, expert, st, policy)
    train_data = _loader(box, st.n_samples, "train", True, st, rng, seed)
    dev_data = _loader(box, st.n_dev, "dev", False, st, rng, seed)
    history: list[dict[str, float]] = []

    class Record(Callback):  # the epoch's mean losses
        def end_epoch(self, trainer, output):
            keys = {"mean_train_loss": "train_loss", "mean_dev_loss": "dev_loss"}
            history.append({v: float(output[k]) for k, v in keys.items() if k in output})
            interrupts.check_swallowed()

    trainer = Trainer(
        problem,
        train_data,
        dev_data,
        optimizer=torch.optim.Adam(problem.parameters(), lr=st.lr),
        epochs=st.epochs,
        patience=st.patience,
        warmup=st.warmup,
        epoch_verbose=max(1, st.epochs // 10),
        train_metric="train_loss",
        dev_metric="dev_loss",
        eval_metric="dev_loss",
        callback=Record(),
    )
    t0 = time.perf_counter()
    best = trainer.train()
    wall = time.perf_counter() - t0
    problem.load_state_dict(best)
    net.eval()
    log.info("NeuroMANCER DPC: %d epochs in %.1f s, last %s", len(history), wall, history[-1:])

    def own(s: np.ndarray) -> np.ndarray:  # the policy Node, as NeuroMANCER calls it
        with torch.no_grad():
            return policy({"x": torch.as_tensor(s, dtype=torch.float32)})["u"].double().numpy()

    return Trained(net, own, _summary(wall, net, history), history)
