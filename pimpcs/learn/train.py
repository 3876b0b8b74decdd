"""Training: Adam on ``w1 L1 + w2 L2 + w3 L3 + w4 L4``, seeded and deterministic on CPU."""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from pimpcs.expert.data import Dataset
from pimpcs.learn.losses import LossSet, loss_terms, total_loss
from pimpcs.learn.model import MLP, ModelSettings
from pimpcs.systems.base import System
from pimpcs.util.progress import progress
from pimpcs.util.schema import setting, validate

DTYPES = {"float32": torch.float32, "float64": torch.float64}


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite."""


@dataclass(frozen=True)
class TrainSettings:
    epochs: int = setting(200, ge=1)
    batch_size: int = setting(1024, ge=1)
    lr: float = setting(1e-3, gt=0)
    # the exported controller is float32: train in it
    dtype: str = setting("float32", choices=tuple(DTYPES))
    threads: int = setting(2, ge=1)
    # L2 residual units: "physical" (the paper's) or "increments" (each state component divided
    # by the std of its one-step increment s+ - s over D, so the loss does not depend on units)
    l2_scaling: str = setting("increments", choices=("physical", "increments"))
    # Early stopping: hold out this fraction of D's trajectories (whole trajectories, seeded)
    # and stop once their loss has not improved for `patience` epochs, keeping the best weights.
    # 0 / null: train all `epochs` on all of D (the paper's protocol).
    val_fraction: float = setting(0.0, ge=0, lt=1)
    patience: int | None = setting(None, ge=1)
    # learning-rate schedule over `epochs`: constant (paper), cosine (to lr * min_lr_factor), or
    # plateau (x0.5 after patience // 2 epochs without improvement of the held-out loss)
    lr_schedule: str = setting("constant", choices=("constant", "cosine", "plateau"))
    min_lr_factor: float = setting(0.01, gt=0, le=1)

    def __post_init__(self) -> None:
        validate(self, "train")
        if self.patience is not None and self.val_fraction == 0:
            raise ValueError(
                f"train.patience={self.patience} needs a held-out loss: set train.val_fraction "
                f"(e.g. 0.1)"
            )
        if self.lr_schedule == "plateau" and (self.patience is None or self.patience < 2):
            raise ValueError("train.lr_schedule=plateau needs train.patience >= 2")


@dataclass
class TrainResult:
    model: MLP
    history: list[dict[str, float]] = field(default_factory=list)  # per-epoch mean terms
    wall_s: float = 0.0
    epochs: int = 0  # epochs trained
    best_epoch: int | None = None  # epoch of the kept weights (early stopping), else None


EpochCallback = Callable[[int, dict[str, float]], None]


def train(
    data: Dataset,
    p: System,
    ls: LossSet,
    ms: ModelSettings,
    ts: TrainSettings,
    seed: int,
    P: np.ndarray | None = None,
    aux: np.ndarray | None = None,
    on_epoch: EpochCallback | None = None,
    show_progress: bool = True,
) -> TrainResult:
    """Fit the surrogate; ``on_epoch(epoch, {term: mean, 'loss': mean})`` after each epoch."""
    torch.manual_seed(seed)
    torch.set_num_threads(ts.threads)
    torch.use_deterministic_algorithms(True)
    dt = DTYPES[ts.dtype]
    rng = np.random.default_rng(seed)

    model = MLP(ms, p.nx, p.nu).to(dt)
    if ms.normalize:
        model.set_normalization(data.s, data.u_c)

    def T(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=dt)

    s, u, sp = T(data.s), T(data.u_c), T(data.s_plus)
    held = np.zeros(len(data.s), dtype=bool)
    if ts.val_fraction > 0:
        trajs = np.unique(data.traj)
        k = max(1, round(ts.val_fraction * len(trajs)))
        pick = np.random.default_rng([seed, 2718]).choice(trajs, size=k, replace=False)
        held = np.isin(data.traj, pick)
    sv, uv, spv = s[held], u[held], sp[held]
    s, u, sp = s[~held], u[~held], sp[~held]
    Pt = T(P) if P is not None else None
    l2_scale = None
    if ts.l2_scaling == "increments":
        l2_scale = T(np.maximum((data.s_plus - data.s).std(0), 1e-8))
    use_aux = ls.uses_aux and aux is not None and len(aux) > 0
    sa = T(aux) if use_aux else None
    n = len(s)
    n_batches = max(1, math.ceil(n / ts.batch_size))
    opt = torch.optim.Adam(model.parameters(), lr=ts.lr, fused=True)
    sched: Any = None
    if ts.lr_schedule == "cosine":
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=ts.epochs, eta_min=ts.lr * ts.min_lr_factor
        )
    elif ts.lr_schedule == "plateau":
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt,
            factor=0.5,
            patience=max(1, (ts.patience or 2) // 2),
            min_lr=ts.lr * ts.min_lr_factor,
        )
    res = TrainResult(model=model)
    best, best_state, since = math.inf, None, 0

    def held_out_loss() -> float:
        with torch.no_grad():
            return total_loss(ls, loss_terms(model, p, ls, sv, uv, spv, None, Pt, l2_scale)).item()

    t0 = time.perf_counter()
    with progress(
        total=ts.epochs, desc=f"train {ls.name}", unit="epoch", disable=not show_progress
    ) as bar:
        for epoch in range(ts.epochs):
            perm = torch.as_tensor(rng.permutation(n))
            aux_perm = torch.as_tensor(rng.permutation(len(sa))) if use_aux else None
            sums: dict[str, float] = {}
            for b in range(n_batches):
                idx = perm[b * ts.batch_size : (b + 1) * ts.batch_size]
                s_aux = None
                if aux_perm is not None:
                    k = len(aux_perm) // n_batches
                    s_aux = sa[aux_perm[b * k : (b + 1) * k]]
                terms = loss_terms(model, p, ls, s[idx], u[idx], sp[idx], s_aux, Pt, l2_scale)
                loss = total_loss(ls, terms)
                if not torch.isfinite(loss):
                    raise TrainingDiverged(
                        f"loss became {loss.item()} at epoch {epoch}, batch {b} "
                        f"(terms: { {k: v.item() for k, v in terms.items()} })"
                    )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + v.item()
                sums["loss"] = sums.get("loss", 0.0) + loss.item()
            means = {k: v / n_batches for k, v in sums.items()}
            stop = False
            if len(sv):
                means["val_loss"] = vl = held_out_loss()
                if vl < best:
                    best, since, res.best_epoch = vl, 0, epoch
                    best_state = copy.deepcopy(model.state_dict())
                else:
                    since += 1
                    stop = ts.patience is not None and since >= ts.patience
            if isinstance(sched, torch.optim.lr_scheduler.ReduceLROnPlateau):
                sched.step(means["val_loss"])
            elif sched is not None:
                sched.step()
            if sched is not None:
                means["lr"] = opt.param_groups[0]["lr"]
            res.history.append(means)
            res.epochs = epoch + 1
            if on_epoch is not None:
                on_epoch(epoch, means)
            bar.update(1)
            bar.set_postfix(loss=f"{means['loss']:.3g}")
            if stop:
                break
    if best_state is not None and ts.patience is not None:
        model.load_state_dict(best_state)  # the weights of the best held-out loss
    res.wall_s = time.perf_counter() - t0
    model.eval()
    return res
