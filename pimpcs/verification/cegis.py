"""Counterexample-guided fine-tuning: prove, falsify above the proved level, add the violating
states to the auxiliary set that L3~ (and L4~) use, fine-tune, prove again; the proved level per
round says whether the proof grows.

The fine-tuning is the training's own objective (:func:`pimpcs.learn.losses.loss_terms` and
:func:`~pimpcs.learn.losses.total_loss` of the run's loss set on D and the auxiliary states),
warm-started from the current network with Adam, so round ``k`` changes the controller only as
much as a few epochs of the run's training would.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from pimpcs.expert.data import Dataset
from pimpcs.learn.losses import LossSet, loss_terms, total_loss
from pimpcs.learn.model import MLP
from pimpcs.systems.base import System
from pimpcs.verification.enclosure import ClosedLoop, Network
from pimpcs.verification.falsify import on_level, ratio, refine
from pimpcs.verification.region import prove_region

log = logging.getLogger(__name__)


@dataclass
class CegisResult:
    model: MLP
    rounds: list[dict[str, Any]] = field(default_factory=list)  # per round: level, boxes, ...
    aux: np.ndarray | None = None  # the auxiliary set at the end (with the counterexamples)

    @property
    def levels(self) -> list[float]:
        return [r["level"] for r in self.rounds]


def counterexamples(
    cl: ClosedLoop, P: np.ndarray, alpha: float, c_lo: float, c_hi: float, n: int, seed: int
) -> np.ndarray:
    """Violating states in ``c_lo <= V <= c_hi``: ``8 n`` random states (levels log-uniform),
    the ``n`` worst refined by gradient ascent; those that violate."""
    rng = np.random.default_rng(seed)
    lv = np.exp(rng.uniform(np.log(c_lo), np.log(c_hi), 8 * n))
    s = on_level(P, lv, rng)
    r = ratio(cl, P, s)
    top = s[np.argsort(-r)[:n]]
    cand = np.concatenate([top, refine(cl, P, top, steps=30)])
    return cand[ratio(cl, P, cand) > 1 - alpha]


def fine_tune(
    model: MLP,
    system: System,
    data: Dataset,
    ls: LossSet,
    P: np.ndarray,
    aux: np.ndarray,
    epochs: int,
    lr: float,
    batch_size: int = 1024,
    seed: int = 0,
) -> MLP:
    """A copy of ``model`` after ``epochs`` of Adam on the loss set (torch autograd)."""
    m = copy.deepcopy(model).train()
    dt = next(m.parameters()).dtype
    g = torch.Generator().manual_seed(seed)
    T = lambda a: torch.as_tensor(np.asarray(a), dtype=dt)  # noqa: E731
    s, u, sp, sa, Pt = T(data.s), T(data.u_c), T(data.s_plus), T(aux), T(P)
    opt = torch.optim.Adam(m.parameters(), lr=lr)
    n = len(s)
    nb = max(1, math.ceil(n / batch_size))
    for _ in range(epochs):
        perm = torch.randperm(n, generator=g)
        aperm = torch.randperm(len(sa), generator=g)
        k = max(1, len(sa) // nb)
        for b in range(nb):
            idx = perm[b * batch_size : (b + 1) * batch_size]
            s_aux = sa[aperm[(b * k) % len(sa) : (b * k) % len(sa) + k]] if ls.uses_aux else None
            terms = loss_terms(m, system, ls, s[idx], u[idx], sp[idx], s_aux, Pt)
            loss = total_loss(ls, terms)
            opt.zero_grad()
            loss.backward()
            opt.step()
    return m.eval()


def cegis(
    model: MLP,
    system: System,
    data: Dataset,
    ls: LossSet,
    P: np.ndarray,
    aux: np.ndarray,
    *,
    rounds: int = 3,
    epochs: int = 5,
    lr: float = 1e-4,
    n_cex: int = 256,
    cex_weight: int = 4,
    alpha: float = 1e-3,
    substeps: int = 10,
    c_in: float | None = None,
    c_max: float | None = None,
    prove: dict[str, Any] | None = None,
    seed: int = 0,
    on_round: Callable[[int, dict[str, Any]], None] | None = None,
) -> CegisResult:
    """``rounds`` of falsify -> add counterexamples (each repeated ``cex_weight`` times) to
    ``aux`` -> fine-tune -> prove; round 0 is the given model. ``prove``: keyword arguments of
    :func:`~pimpcs.verification.region.prove_region` (``time_limit``, ``max_boxes``, ...);
    ``on_round(k, record)`` after each round (e.g. ``verify/level`` to MLflow at step ``k``)."""
    if not ls.uses_aux:
        raise ValueError(f"loss_set={ls.name}: cegis feeds L3~ / L4~, which this loss set lacks")
    prove = dict(prove or {})
    aux = np.asarray(aux, float)
    cur = model
    out = CegisResult(model)
    for k in range(rounds + 1):
        t0 = time.perf_counter()
        cl = ClosedLoop(system, Network.from_module(cur), substeps)
        pr = prove_region(cl, P, alpha, c_in=c_in, c_max=c_max, seed=seed + k, **prove)
        lo = pr.level if pr.level > 0 else (c_in or pr.inner_level or 1e-6)
        hi = max(lo * 4.0, c_max or 0.0)
        cex = counterexamples(cl, P, alpha, lo, hi, n_cex, seed + 1000 + k)
        rec = {
            "round": k,
            "level": pr.level,
            "inner_level": pr.inner_level,
            "boxes": pr.boxes,
            "prove_s": pr.wall_s,
            "counterexamples": len(cex),
            "aux": len(aux),
        }
        log.info("cegis round %d: level %.4g, %d counterexamples", k, pr.level, len(cex))
        if k < rounds:
            if len(cex):
                aux = np.concatenate([aux, np.repeat(cex, cex_weight, 0)])
            cur = fine_tune(cur, system, data, ls, P, aux, epochs, lr, seed=seed + k)
        rec["wall_s"] = time.perf_counter() - t0
        out.rounds.append(rec)
        if on_round is not None:
            on_round(k, rec)
    out.model, out.aux = cur, aux
    return out


__all__ = ["CegisResult", "cegis", "counterexamples", "fine_tune"]
