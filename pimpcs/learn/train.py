"""Training: Adam on ``w1 L1 + w2 L2 + w3 L3 + w4 L4``, seeded and deterministic on CPU."""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from pimpcs.expert.data import Dataset
from pimpcs.learn.compiled import CompiledStep, KernelSpec, base_terms, term_columns
from pimpcs.learn.diagnostics import diagnostic_rows, term_diagnostics
from pimpcs.learn.losses import TERMS, LossSet, loss_terms, term_values, total_loss
from pimpcs.learn.model import MLP, ModelSettings, StackedMLP
from pimpcs.systems.base import System
from pimpcs.util.progress import progress
from pimpcs.util.schema import setting, validate

DTYPES = {"float32": torch.float32, "float64": torch.float64}
log = logging.getLogger(__name__)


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
    # the training step: "compiled" (one C call per step for all members, pimpcs.learn.compiled;
    # falls back to torch, logged, where it cannot be built) or "torch" (autograd, the reference)
    kernel: str = setting("compiled", choices=("compiled", "torch"))
    # per-term diagnostics (pimpcs.learn.diagnostics) every this many epochs and at the last
    # one, on a fixed batch of `diagnostics_rows` rows of D (and as many auxiliary states); 0: off
    diagnostics_every: int = setting(5, ge=0)
    diagnostics_rows: int = setting(2048, ge=1)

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
    # per-term diagnostics ({"epoch": e, "<term>/<stat>": v}, pimpcs.learn.diagnostics)
    diagnostics: list[dict[str, float]] = field(default_factory=list)


EpochCallback = Callable[[int, dict[str, float]], None]


def _l2_scale(data: Dataset, settings: TrainSettings, dt: torch.dtype) -> torch.Tensor | None:
    """``train.l2_scaling=increments``: the std of each component's one-step increment over D."""
    if settings.l2_scaling != "increments":
        return None
    return torch.as_tensor(np.maximum((data.s_plus - data.s).std(0), 1e-8), dtype=dt)


def _cosine(opt: torch.optim.Optimizer, settings: TrainSettings) -> Any:
    """``train.lr_schedule=cosine``: lr annealed to ``lr * min_lr_factor`` over the epochs."""
    if settings.lr_schedule != "cosine":
        return None
    return torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=settings.epochs, eta_min=settings.lr * settings.min_lr_factor
    )


def _weights(lss: Sequence[LossSet], terms: Sequence[str], dt: torch.dtype) -> torch.Tensor:
    """(members, terms): each member's weight of each term, 0 where its loss set has none."""
    return torch.tensor([[q.weight(t) if t in q.terms else 0.0 for t in terms] for q in lss],
                        dtype=dt)  # fmt: skip


def _diagnose_now(settings: TrainSettings, epoch: int) -> bool:
    every = settings.diagnostics_every
    return every > 0 and (epoch % every == 0 or epoch == settings.epochs - 1)


_FALLBACK: dict[Any, str] = {}  # kernel spec -> why it could not be built (logged once)


def _compiled(
    settings: TrainSettings,
    stacked: StackedMLP,
    system: System,
    model_settings: ModelSettings,
    order: list[str],
    lss: list[LossSet],
    D: torch.Tensor,
    sa_flat: torch.Tensor | None,
    Pt: torch.Tensor | None,
    l2_scale: torch.Tensor | None,
    kernel_cache: str | None,
) -> Any:
    """The compiled step for this training (``settings.kernel == "compiled"``), else None."""
    if settings.kernel != "compiled":
        return None
    wd = _weights(lss, ("L1", "L2", "L3", "L4"), D.dtype)  # the means over D
    wa = _weights(lss, ("L3~", "L4~"), D.dtype)  # the means over D and the auxiliary rows
    ks = KernelSpec(
        system,
        model_settings.hidden,
        model_settings.depth,
        model_settings.activation,
        base_terms(order),
        settings.dtype,
        lss[0].forms,
    )
    if ks in _FALLBACK:
        return None
    try:
        return CompiledStep(stacked, ks, D, sa_flat, Pt, l2_scale, wd, wa, kernel_cache)
    except (RuntimeError, OSError, NotImplementedError) as e:
        _FALLBACK[ks] = str(e)
        log.warning("train.kernel=compiled: cannot build the step (%s); torch's autograd", e)
        return None


def train(
    data: Dataset,
    system: System,
    loss_set: LossSet,
    model_settings: ModelSettings,
    settings: TrainSettings,
    seed: int,
    P: np.ndarray | None = None,
    aux: np.ndarray | None = None,
    on_epoch: EpochCallback | None = None,
    show_progress: bool = True,
    kernel_cache: str | None = None,
) -> TrainResult:
    """Fit the surrogate; ``on_epoch(epoch, {term: mean, 'loss': mean})`` after each epoch.

    The ensemble's loop with one member (so a run trained alone equals its ensemble member bit
    for bit), plus what only a run alone can have: the held-out split, early stopping and the
    plateau schedule (``train.val_fraction``, ``patience``, ``lr_schedule=plateau``; these
    train with torch's autograd).
    """
    return _fit(
        data,
        system,
        [loss_set],
        model_settings,
        settings,
        [seed],
        P,
        [aux],
        [on_epoch],
        show_progress,
        kernel_cache,
    )[0]


def train_ensemble(
    data: Dataset,
    system: System,
    loss_set: LossSet | Sequence[LossSet],
    model_settings: ModelSettings,
    settings: TrainSettings,
    seeds: list[int],
    P: np.ndarray | None = None,
    aux: Sequence[np.ndarray | None] | None = None,
    show_progress: bool = True,
    on_epoch: Sequence[EpochCallback | None] | None = None,
    kernel_cache: str | None = None,
) -> list[TrainResult]:
    """:func:`train` for several runs at once: one stacked ensemble, one optimiser step for all.

    Member ``i`` trains with seed ``seeds[i]``, loss set ``loss_set[i]`` (or the one
    ``loss_set`` for all: the seeds of a tuning trial; several: the controllers of the
    ablation) and auxiliary states ``aux[i]``; the members share D, the architecture and the
    optimiser settings. Each keeps its own initialisation, batch order and auxiliary states,
    drawn exactly as :func:`train` draws them for that seed and loss set. The forward and
    backward passes run over the stacked weights (:class:`~pimpcs.learn.model.StackedMLP`) and
    (M, B, nx) batches; every member computes the union of the members' terms, weighted 0
    where its loss set has none (an exact zero in its gradient), and Adam works elementwise, so
    each member follows the update :func:`train` would give it, up to float rounding of the
    batched kernels. Early stopping and the plateau schedule stop members at different epochs:
    train those alone.

    ``settings.kernel == "compiled"``: each step is one call of :class:`~pimpcs.learn.compiled.
    CompiledStep` (built once, kept under ``kernel_cache``/kernels when given), which computes
    the same terms and gradients per member; torch's autograd where it cannot be built.
    ``on_epoch[i]``: member ``i``'s callback after each epoch, as in :func:`train`.
    """
    if _alone(settings):
        raise ValueError(
            "train_ensemble: train.val_fraction / patience / lr_schedule=plateau stop members at "
            "different epochs; train those runs one by one"
        )
    if not seeds:
        raise ValueError("train_ensemble: no seeds")
    M = len(seeds)
    lss = list(loss_set) if isinstance(loss_set, (list, tuple)) else [loss_set] * M
    auxs = list(aux) if aux is not None else [None] * M
    ons = list(on_epoch) if on_epoch is not None else [None] * M
    if len(lss) != M or len(auxs) != M:
        raise ValueError(f"train_ensemble: {M} seeds, {len(lss)} loss sets, {len(auxs)} aux sets")
    return _fit(
        data,
        system,
        lss,
        model_settings,
        settings,
        seeds,
        P,
        auxs,
        ons,
        show_progress,
        kernel_cache,
    )


def _alone(settings: TrainSettings) -> bool:
    """Settings that stop a run at its own epoch: a held-out split, early stopping, plateau."""
    return (
        settings.val_fraction > 0
        or settings.patience is not None
        or settings.lr_schedule == "plateau"
    )


def _held_out(data: Dataset, settings: TrainSettings, seed: int) -> np.ndarray:
    """The rows of D's held-out trajectories (``train.val_fraction`` of them, seeded)."""
    held = np.zeros(len(data.s), dtype=bool)
    if settings.val_fraction > 0:
        trajs = np.unique(data.traj)
        k = max(1, round(settings.val_fraction * len(trajs)))
        pick = np.random.default_rng([seed, 2718]).choice(trajs, size=k, replace=False)
        held = np.isin(data.traj, pick)
    return held


def _aux_sets(lss: list[LossSet], auxs: list[np.ndarray | None]) -> tuple[list[bool], int | None]:
    """Which members use their auxiliary states, and the one size of those sets."""
    uses = [bool(q.uses_aux and a is not None and len(a) > 0) for q, a in zip(lss, auxs)]
    n_aux = {len(a) for a, u in zip(auxs, uses) if u}  # type: ignore[arg-type]
    if len(n_aux) > 1:
        raise ValueError(f"train_ensemble: the members' auxiliary sets differ in size {n_aux}")
    if any(uses) and any(q.uses_aux and not u for q, u in zip(lss, uses)):
        raise ValueError("train_ensemble: a member with L3~ / L4~ lacks its auxiliary states")
    if len({q.forms for q in lss}) > 1:
        raise ValueError("train_ensemble: the members' loss forms differ; train those apart")
    return uses, (n_aux.pop() if n_aux else None)


def _scheduler(opt: torch.optim.Optimizer, settings: TrainSettings) -> Any:
    """``train.lr_schedule``: None (constant), cosine, or plateau on the held-out loss."""
    if settings.lr_schedule == "plateau":
        return torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt,
            factor=0.5,
            patience=max(1, (settings.patience or 2) // 2),
            min_lr=settings.lr * settings.min_lr_factor,
        )
    return _cosine(opt, settings)


def _fit(
    data: Dataset,
    system: System,
    lss: list[LossSet],
    model_settings: ModelSettings,
    settings: TrainSettings,
    seeds: list[int],
    P: np.ndarray | None,
    auxs: list[np.ndarray | None],
    on_epoch: list[EpochCallback | None],
    show_progress: bool,
    kernel_cache: str | None,
) -> list[TrainResult]:
    """The one training loop: ``len(seeds)`` members stacked (:func:`train_ensemble`); one
    member alone may hold out trajectories and stop early (:func:`train`).

    Long for a reason: one epoch's steps, held-out loss, diagnostics, schedule and records in
    one place, so a member alone and a member of an ensemble cannot drift apart."""
    M = len(seeds)
    uses, k_aux = _aux_sets(lss, auxs)
    union = set().union(*(q.terms for q in lss))
    order = [t for t in TERMS if t in union]
    torch.set_num_threads(settings.threads)
    torch.use_deterministic_algorithms(True)
    dt = DTYPES[settings.dtype]
    models, rngs = [], []
    for seed in seeds:  # each member's own initial weights and draws
        torch.manual_seed(seed)
        m = MLP(model_settings, system.nx, system.nu).to(dt)
        if model_settings.normalize:
            m.set_normalization(data.s, data.u_c)
        models.append(m)
        rngs.append(np.random.default_rng(seed))
    stacked = StackedMLP(models)

    def T(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=dt)

    nx, nu = system.nx, system.nu
    # s | u_c | s+ side by side: one gather per batch; held-out rows apart (a run alone)
    held = _held_out(data, settings, seeds[0])
    D_all = torch.cat([T(data.s), T(data.u_c), T(data.s_plus)], 1)
    D, D_val = D_all[~held], D_all[held]
    Pt = T(P) if P is not None else None
    l2_scale = _l2_scale(data, settings, dt)
    # per member and term: its weight, 0 where its loss set has no such term
    W = _weights(lss, order, dt)
    sa_flat = None
    if k_aux is not None:  # (M * n_aux, nx); zeros for members without auxiliary terms
        sa_flat = torch.cat([T(a) if u else torch.zeros(k_aux, nx, dtype=dt)
                             for a, u in zip(auxs, uses)])  # fmt: skip
        aux_base = (torch.arange(M) * k_aux)[:, None]  # member i's rows of sa_flat
    n = len(D)
    n_batches = max(1, math.ceil(n / settings.batch_size))

    def rows(x: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
        """``x[i]`` for an (M, B) index: index_select, ~3x faster than advanced indexing."""
        return x.index_select(0, i.reshape(-1)).view(*i.shape, x.shape[-1])

    step = None  # the compiled step as before: not for the runs that hold out or plateau
    if not _alone(settings):
        step = _compiled(
            settings,
            stacked,
            system,
            model_settings,
            order,
            lss,
            D,
            sa_flat,
            Pt,
            l2_scale,
            kernel_cache,
        )
    # the diagnostic batch: the same rows of D for every member, each member's own aux states
    dD = D[torch.as_tensor(diagnostic_rows(n, settings.diagnostics_rows, seeds[0]))].expand(
        M, -1, -1
    )
    dsa = None
    if sa_flat is not None:
        dsa = sa_flat.view(M, k_aux, nx)[:, : min(k_aux, settings.diagnostics_rows)]
    np_dt, W_np = W.numpy().dtype.type, W.numpy()
    opt = torch.optim.Adam(list(stacked.parameters()), lr=settings.lr, fused=True)
    sched: Any = _scheduler(opt, settings)
    results = [TrainResult(model=m) for m in models]
    best, best_state, since = math.inf, None, 0
    names = sorted({q.name for q in lss})
    desc = f"train {names[0] if len(names) == 1 else f'{len(names)} loss sets'}"
    desc += f" x{M}" if M > 1 else ""
    t0 = time.perf_counter()
    with progress(total=settings.epochs, desc=desc, unit="epoch", disable=not show_progress) as bar:
        for epoch in range(settings.epochs):
            perms = torch.stack([torch.as_tensor(r.permutation(n)) for r in rngs])
            aux_perms = None
            if sa_flat is not None:  # drawn only by members that use aux
                aux_perms = torch.stack([
                    torch.as_tensor(r.permutation(k_aux) if u else np.arange(k_aux))
                    for r, u in zip(rngs, uses)
                ]) + aux_base  # fmt: skip
            sums = [dict[str, float]() for _ in range(M)]
            for b in range(n_batches):
                idx = perms[:, b * settings.batch_size : (b + 1) * settings.batch_size]
                aidx = None
                if aux_perms is not None:
                    k = k_aux // n_batches
                    aidx = aux_perms[:, b * k : (b + 1) * k]
                if step is not None:  # writes the gradients; the terms from its row sums
                    nb, kb = idx.shape[1], aidx.shape[1] if aidx is not None else 0
                    tvn = term_columns(step(idx, aidx), order, nb, kb).astype(np_dt)
                    loss_n = (W_np * tvn).sum(-1)  # in the training dtype, as torch's (overflow)
                    vals, lv = tvn.T.tolist(), loss_n.tolist()
                else:
                    batch = rows(D, idx)
                    s_aux = rows(sa_flat, aidx) if aidx is not None else None
                    terms = term_values(
                        stacked, system, union, batch[..., :nx], batch[..., nx : nx + nu],
                        batch[..., nx + nu :], s_aux, Pt, l2_scale, lss[0].forms,
                    )  # fmt: skip
                    tv = torch.stack([terms[t] for t in order], -1)  # (M, terms)
                    loss = (W * tv).sum(-1)
                    vals, lv = tv.T.tolist(), loss.tolist()
                member = [
                    {k: vals[j][i] for j, k in enumerate(order) if k in lss[i].terms}
                    for i in range(M)
                ]
                bad = [i for i in range(M) if not math.isfinite(lv[i])]
                if bad:
                    i = bad[0]
                    raise TrainingDiverged(
                        f"loss became {lv[i]} at epoch {epoch}, batch {b} (seed {seeds[i]}, "
                        f"{lss[i].name}; terms: {member[i]})"
                    )
                if step is None:
                    opt.zero_grad(set_to_none=True)
                    loss.sum().backward()  # member i's gradient only reaches its own weights
                opt.step()
                for i in range(M):
                    for k, v in member[i].items():
                        sums[i][k] = sums[i].get(k, 0.0) + v
                    sums[i]["loss"] = sums[i].get("loss", 0.0) + lv[i]
            means = [{k: v / n_batches for k, v in sums[i].items()} for i in range(M)]
            stop = False
            if len(D_val):  # a run alone: its held-out loss, the best weights kept
                stacked.unstack(models)
                with torch.no_grad():
                    vl = total_loss(lss[0], loss_terms(
                        models[0], system, lss[0], D_val[:, :nx], D_val[:, nx : nx + nu],
                        D_val[:, nx + nu :], None, Pt, l2_scale,
                    )).item()  # fmt: skip
                means[0]["val_loss"] = vl
                if vl < best:
                    best, since, results[0].best_epoch = vl, 0, epoch
                    best_state = copy.deepcopy(models[0].state_dict())
                else:
                    since += 1
                    stop = settings.patience is not None and since >= settings.patience
            if _diagnose_now(settings, epoch):
                dg = term_diagnostics(
                    stacked, system, lss, dD[..., :nx], dD[..., nx : nx + nu], dD[..., nx + nu :],
                    dsa, Pt, l2_scale,
                )  # fmt: skip
                for r, g in zip(results, dg):
                    r.diagnostics.append({"epoch": epoch, **g})
            if isinstance(sched, torch.optim.lr_scheduler.ReduceLROnPlateau):
                sched.step(means[0]["val_loss"])
            elif sched is not None:
                sched.step()
            for i, r in enumerate(results):
                if sched is not None:
                    means[i]["lr"] = opt.param_groups[0]["lr"]
                r.history.append(means[i])
                r.epochs = epoch + 1
                if on_epoch[i] is not None:
                    on_epoch[i](epoch, means[i])  # type: ignore[misc]
            bar.update(1)
            if M == 1:
                bar.set_postfix(loss=f"{results[0].history[-1]['loss']:.3g}")
            if stop:
                break
    wall = time.perf_counter() - t0
    stacked.unstack(models)  # the trained weights back into each member's own module
    if best_state is not None and settings.patience is not None:
        models[0].load_state_dict(best_state)  # the weights of the best held-out loss
    for m, r in zip(models, results):
        m.eval()
        r.wall_s = wall / M
    return results
