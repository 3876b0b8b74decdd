"""Counterexample-guided fine-tuning: prove, falsify above the proved level, add the violating
states to the auxiliary set that L3~ (and L4~) use, fine-tune, prove again; the proved level per
round says whether the proof grows.

The fine-tuning is the training's own objective (:func:`pimpcs.learn.losses.loss_terms` and
:func:`~pimpcs.learn.losses.total_loss` of the run's loss set on D and the auxiliary states,
with the run's L2 scaling), warm-started from the current network with Adam, so round ``k``
changes the controller only as much as a few epochs of the run's training would.

Two ``P`` are in play. The loss's ``P`` (the run's Lyapunov profile, what L3~ asks to decrease)
stays the training ``P`` in every round. The proof's ``P`` is, by default (``prove_P="fit"``),
:func:`~pimpcs.verification.region.fit_closed_loop_P` re-fitted to each round's loop (the run's
``P`` proves nothing on a real controller, docs/verification.md); ``prove_P="train"`` proves with
the loss's ``P``. Each round's closed loop is centred at its own fixed point (a fine-tuned network
moves it), as :func:`~pimpcs.verification.controller.verify_controller_dir` does; the
counterexamples are found in the centred coordinates and added to the auxiliary set as plant
states.
"""

from __future__ import annotations

import copy
import dataclasses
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
from pimpcs.verification.ball import BallProof
from pimpcs.verification.controller import prove_with
from pimpcs.verification.enclosure import ClosedLoop, Network, quad
from pimpcs.verification.falsify import on_level, ratio, refine
from pimpcs.verification.region import choose_band, fit_closed_loop_P

log = logging.getLogger(__name__)
PROVE_P = ("fit", "train")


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
    the ``n`` worst refined by gradient ascent; those that violate. In ``cl``'s centred
    coordinates ``z = s - s*`` (add ``cl.c`` for the plant's states)."""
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
    l2_scale: np.ndarray | None = None,
    history: list[dict[str, float]] | None = None,
) -> MLP:
    """A copy of ``model`` after ``epochs`` of Adam on the loss set (torch autograd).
    ``l2_scale``: the run's L2 scaling (``None``: physical units); ``history``, where given,
    gets each epoch's mean terms and loss appended."""
    m = copy.deepcopy(model).train()
    dt = next(m.parameters()).dtype
    g = torch.Generator().manual_seed(seed)
    T = lambda a: torch.as_tensor(np.asarray(a), dtype=dt)  # noqa: E731
    s, u, sp, sa, Pt = T(data.s), T(data.u_c), T(data.s_plus), T(aux), T(P)
    scale = T(l2_scale) if l2_scale is not None else None
    opt = torch.optim.Adam(m.parameters(), lr=lr)
    n = len(s)
    nb = max(1, math.ceil(n / batch_size))
    for _ in range(epochs):
        perm = torch.randperm(n, generator=g)
        aperm = torch.randperm(len(sa), generator=g)
        k = max(1, len(sa) // nb)
        sums: dict[str, float] = {}
        for b in range(nb):
            idx = perm[b * batch_size : (b + 1) * batch_size]
            s_aux = sa[aperm[(b * k) % len(sa) : (b * k) % len(sa) + k]] if ls.uses_aux else None
            terms = loss_terms(m, system, ls, s[idx], u[idx], sp[idx], s_aux, Pt, scale)
            loss = total_loss(ls, terms)
            opt.zero_grad()
            loss.backward()
            opt.step()
            for name, v in {**terms, "loss": loss}.items():
                sums[name] = sums.get(name, 0.0) + float(v.detach())
        if history is not None:
            history.append({name: v / nb for name, v in sums.items()})
    return m.eval()


def _ball_record(ball: BallProof | None, alpha: float) -> dict[str, float] | None:
    """The ball's radius and bound (``a + L < sqrt(1 - alpha)``; ``slack`` what is left): the
    ball's level moves only in the steps of its bisection of ``R``, its bound continuously."""
    if ball is None or ball.bound is None:
        return None
    b = ball.bound
    slack = float(np.sqrt(1 - alpha) - b.a - b.L)
    return {"R": b.R, "a": b.a, "L": b.L, "e": b.e, "slack": slack, "trials": len(ball.tried)}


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
    prove_P: str = "fit",
    float32: bool = False,
    batch_size: int = 1024,
    l2_scale: np.ndarray | None = None,
    seed: int = 0,
    on_round: Callable[[int, dict[str, Any]], None] | None = None,
) -> CegisResult:
    """``rounds`` of falsify -> add counterexamples (each repeated ``cex_weight`` times) to
    ``aux`` -> fine-tune -> prove; round 0 is the given model.

    ``P`` is the loss's (L3~'s) Lyapunov profile; the proof's is ``prove_P``: ``"fit"``
    (:func:`~pimpcs.verification.region.fit_closed_loop_P` of each round's loop, centred at its
    fixed point) or ``"train"`` (``P`` itself). ``c_in`` / ``c_max``: the proof's band (default
    :func:`~pimpcs.verification.region.choose_band`'s, per round); counterexamples are searched
    from the proved level up to ``max(4 level, c_max)``. ``prove``: keyword arguments of
    :func:`~pimpcs.verification.region.prove_region` (``time_limit``, ``max_boxes``, ...);
    ``float32``: cover the float32 network's evaluation error (``u_tol``, as
    :func:`~pimpcs.verification.controller.prove_with`). ``batch_size`` / ``l2_scale``: the
    run's (``train.batch_size``, ``train.l2_scaling``). ``on_round(k, record)`` after each
    round (e.g. ``verify/level`` to MLflow at step ``k``)."""
    if not ls.uses_aux:
        raise ValueError(f"loss_set={ls.name}: cegis feeds L3~ / L4~, which this loss set lacks")
    if prove_P not in PROVE_P:
        raise ValueError(f"prove_P={prove_P!r} is invalid: valid are {list(PROVE_P)}")
    prove = dict(prove or {})
    time_limit = float(prove.pop("time_limit", 600.0))
    c_top = float(prove.get("c_top", 1e3))
    P_train = np.asarray(P, float)
    aux = np.asarray(aux, float)
    cur = model
    out = CegisResult(model)
    for k in range(rounds + 1):
        t0 = time.perf_counter()
        cl = ClosedLoop(system, Network.from_module(cur), substeps)
        cl = dataclasses.replace(cl, center=cl.fixed_point())
        Pk = fit_closed_loop_P(cl) if prove_P == "fit" else P_train
        lo_b, hi_b = c_in, c_max
        if lo_b is None or hi_b is None:
            ci, cm, _ = choose_band(cl, Pk, alpha, c_top, seed=seed + k)
            lo_b = ci if lo_b is None else lo_b
            hi_b = cm if hi_b is None else hi_b
        _, pr = prove_with(
            cl, Pk, alpha, float32, time_limit, c_in=lo_b, c_max=hi_b, seed=seed + k, **prove
        )
        lo = pr.level if pr.level > 0 else (lo_b or pr.inner_level or 1e-6)
        hi = max(lo * 4.0, hi_b or 0.0)
        cex = counterexamples(cl, Pk, alpha, lo, hi, n_cex, seed + 1000 + k)
        fx = pr.falsified
        rec: dict[str, Any] = {
            "round": k,
            "P": prove_P,
            "level": pr.level,
            "inner_level": pr.inner_level,
            "ball_level": pr.ball.level if pr.ball is not None else 0.0,
            "ball": _ball_record(pr.ball, alpha),
            "boxes": pr.boxes,
            "prove_s": pr.wall_s,
            "failure": pr.failure,
            "band": [lo_b, hi_b],
            "worst_ratio": fx.ratio if fx is not None else None,  # the falsifier's, above level
            "worst_V": fx.v if fx is not None else None,
            "counterexamples": len(cex),
            "cex_range": [lo, hi],  # searched; "cex_V": where the violations found lie
            "cex_V": [float(v.min()), float(v.max())] if len(v := quad(cex, Pk)) else None,
            "center": cl.c.tolist(),
            "rho_A": float(np.max(np.abs(np.linalg.eigvals(cl.A_cl())))),
            "aux": len(aux),
        }
        log.info(
            "cegis round %d (P=%s): level %.4g (ball %.4g), worst ratio %s, %d counterexamples",
            k, prove_P, pr.level, rec["ball_level"], rec["worst_ratio"], len(cex),
        )  # fmt: skip
        if k < rounds:
            if len(cex):  # plant states: the search's coordinates are centred at s*
                aux = np.concatenate([aux, np.repeat(cex + cl.c, cex_weight, 0)])
            hist: list[dict[str, float]] = []
            cur = fine_tune(
                cur, system, data, ls, P_train, aux, epochs, lr, batch_size, seed + k,
                l2_scale, hist,
            )  # fmt: skip
            rec["train_loss"] = hist[-1]["loss"] if hist else None
            rec["train_terms"] = hist[-1] if hist else {}
        rec["wall_s"] = time.perf_counter() - t0
        out.rounds.append(rec)
        if on_round is not None:
            on_round(k, rec)
    out.model, out.aux = cur, aux
    return out


__all__ = ["PROVE_P", "CegisResult", "cegis", "counterexamples", "fine_tune"]
