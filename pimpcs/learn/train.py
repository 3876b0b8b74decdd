"""Training: Adam on ``w1 L1 + w2 L2 + w3 L3 + w4 L4``, seeded and deterministic on CPU."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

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

    def __post_init__(self) -> None:
        validate(self, "train")


@dataclass
class TrainResult:
    model: MLP
    history: list[dict[str, float]] = field(default_factory=list)  # per-epoch mean terms
    wall_s: float = 0.0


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
    Pt = T(P) if P is not None else None
    l2_scale = None
    if ts.l2_scaling == "increments":
        l2_scale = T(np.maximum((data.s_plus - data.s).std(0), 1e-8))
    use_aux = ls.uses_aux and aux is not None and len(aux) > 0
    sa = T(aux) if use_aux else None
    n = len(s)
    n_batches = max(1, math.ceil(n / ts.batch_size))
    opt = torch.optim.Adam(model.parameters(), lr=ts.lr, fused=True)
    res = TrainResult(model=model)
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
            res.history.append(means)
            if on_epoch is not None:
                on_epoch(epoch, means)
            bar.update(1)
            bar.set_postfix(loss=f"{means['loss']:.3g}")
    res.wall_s = time.perf_counter() - t0
    model.eval()
    return res
