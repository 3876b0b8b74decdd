"""What each loss term does during training: its value, where its hinge is active, and the
gradient it sends to the network's parameters.

A term's value says little about what it does to training: the paper's L4 on a position
constraint can be positive with exactly zero gradient (its Euler successor does not depend on
the control), and L2's value is mostly a floor the network cannot change. So for each term
``t`` with weight ``w_t`` this measures, on a fixed diagnostic batch (rows of D and of the
auxiliary states, the same at every epoch):

- ``value``: the term (the batch mean of its rows);
- ``active``: for a hinge (L3, L3~, L4, L4~), the fraction of rows where it is positive;
- ``grad_norm``: ``||d(w_t t)/d theta||``, the weighted term's gradient over all parameters;
- ``grad_share``: ``grad_norm_t / sum_j grad_norm_j``, its share of the gradient magnitude;
- ``grad_cos``: the cosine between its gradient and the total loss's, the direction it pulls
  relative to the update (negative: against the sum of the others).

One autograd pass per term (``torch.autograd.grad``), on a stacked ensemble per member: each
member's terms reach only its own slice of the stacked weights, so the norms over a member's
slices are that member's. Nothing here changes training (no optimiser, gradients not kept).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from pimpcs.learn.losses import HINGES, TERMS, LossSet, term_label, term_rows
from pimpcs.systems.base import System

STATS = ("value", "active", "grad_norm", "grad_share", "grad_cos")


def diagnostic_rows(n: int, k: int, seed: int = 0) -> np.ndarray:
    """A fixed, seeded choice of ``min(n, k)`` row indices (the diagnostic batch)."""
    rng = np.random.default_rng([seed, 31337])
    return np.sort(rng.choice(n, size=min(n, k), replace=False))


def term_diagnostics(
    model: torch.nn.Module,
    system: System,
    lss: Sequence[LossSet],
    s: torch.Tensor,
    u_c: torch.Tensor,
    s_plus: torch.Tensor,
    s_aux: torch.Tensor | None = None,
    P: torch.Tensor | None = None,
    l2_scale: torch.Tensor | None = None,
) -> list[dict[str, float]]:
    """``{f"{term}/{stat}": value}`` for each member (``lss[i]`` its loss set), over the terms
    it uses (stats in :data:`STATS`; ``active`` for hinges only).

    ``model``: an :class:`~pimpcs.learn.model.MLP` (one member; ``s`` (B, nx)) or a
    :class:`~pimpcs.learn.model.StackedMLP` of ``len(lss)`` members (``s`` (M, B, nx), ``s_aux``
    (M, K, nx)). All members must share forms (as in training).
    """
    M = len(lss)
    stacked = s.dim() == 3
    union = set().union(*(q.terms for q in lss))
    order = [t for t in TERMS if t in union]
    params = [q for q in model.parameters() if q.requires_grad]
    with torch.enable_grad():
        rows = term_rows(model, system, union, s, u_c, s_plus, s_aux, P, l2_scale, lss[0].forms)
        W = torch.tensor(
            [[q.weight(t) if t in q.terms else 0.0 for t in order] for q in lss], dtype=s.dtype
        )  # (M, terms)
        means = torch.stack([rows[t].mean(-1).reshape(M) for t in order], -1)  # (M, terms)
        weighted = W * means

        def per_member(gs: Sequence[torch.Tensor | None]) -> torch.Tensor:
            """(M, n_params) flattened per-member gradient."""
            flat = [
                (torch.zeros_like(q) if g is None else g).reshape(M if stacked else 1, -1)
                for q, g in zip(params, gs)
            ]
            return torch.cat(flat, -1)

        grads = []
        for j in range(len(order)):
            g = torch.autograd.grad(
                weighted[:, j].sum(), params, retain_graph=True, allow_unused=True
            )
            grads.append(per_member(g))
    G = torch.stack(grads, 1).detach()  # (M, terms, n_params)
    total = G.sum(1)  # (M, n_params): the gradient of the loss
    norms = G.norm(dim=-1)  # (M, terms)
    tnorm = total.norm(dim=-1)  # (M,)
    out = []
    for i, q in enumerate(lss):
        d: dict[str, float] = {}
        denom = float(sum(norms[i, j] for j, t in enumerate(order) if t in q.terms))
        for j, t in enumerate(order):
            if t not in q.terms:
                continue
            d[f"{t}/value"] = float(means[i, j].detach())
            if t in HINGES:
                r = rows[t].reshape(M, -1)[i] if stacked else rows[t].reshape(1, -1)[0]
                d[f"{t}/active"] = float((r > 0).double().mean())
            d[f"{t}/grad_norm"] = float(norms[i, j])
            d[f"{t}/grad_share"] = float(norms[i, j]) / denom if denom > 0 else 0.0
            nt, nj = float(tnorm[i]), float(norms[i, j])
            d[f"{t}/grad_cos"] = float(G[i, j] @ total[i]) / (nj * nt) if nj > 0 < nt else 0.0
        out.append(d)
    return out


def plot_shares(history: Sequence[dict[str, float]], path, title: str = ""):
    """Each term's gradient share (and, dashed, its active fraction) and gradient norm against
    the epoch, from the ``diagnostics`` of a :class:`~pimpcs.learn.train.TrainResult`: integer
    epoch ticks, legends outside the axes, a norm of exactly 0 drawn as an open marker on the
    axis's floor (a log axis has no 0)."""
    # matplotlib is imported where used: importing this module does not load it
    # (docs/development.md, Imports)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    epochs = np.array([h["epoch"] for h in history], dtype=int)
    terms = [t for t in TERMS if any(f"{t}/grad_share" in h for h in history)]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.0), constrained_layout=True)
    norms = {t: np.array([h.get(f"{t}/grad_norm", np.nan) for h in history]) for t in terms}
    pos = np.concatenate([v[v > 0] for v in norms.values()] or [np.array([1.0])])
    floor = float(pos.min()) / 10 if len(pos) else 1e-12
    for k, t in enumerate(terms):
        c, lab = f"C{k}", term_label(t)
        axes[0].plot(epochs, [h.get(f"{t}/grad_share", np.nan) for h in history], "-o", ms=3,
                     color=c, label=lab)  # fmt: skip
        if t in HINGES:
            axes[0].plot(epochs, [h.get(f"{t}/active", np.nan) for h in history], "--",
                         color=c, label=f"{lab}: fraction of rows active")  # fmt: skip
        v = norms[t]
        axes[1].semilogy(epochs, np.where(v > 0, v, np.nan), "-o", ms=3, color=c, label=lab)
        zero = v == 0
        if zero.any():
            axes[1].plot(epochs[zero], np.full(zero.sum(), floor), "o", mfc="none", color=c,
                         label=f"{lab}: exactly 0")  # fmt: skip
    axes[0].set(xlabel="epoch", ylabel="share of the gradient norm (0-1)", ylim=(-0.02, 1.02))
    axes[1].set(xlabel="epoch", ylabel="gradient norm ||d(w t)/d theta|| (log)")
    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.suptitle(
        (title or "loss terms")
        + f": gradient shares and norms on the diagnostic batch of D (training data), "
        f"{len(epochs)} epochs diagnosed"
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
