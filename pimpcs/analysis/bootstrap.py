"""The pigeonhole bootstrap (Owen, 2007, Ann. Appl. Stat. 1(2), 386-411) of the weighted
difference in rate: :mod:`pimpcs.analysis.inference`'s ``method=PIGEONHOLE`` and the check of
its closed form (that module's docstring says why it is not the default)."""

from __future__ import annotations

import numpy as np

from pimpcs.analysis.moments import Table, as_tables, weights


def pigeonhole(
    a: Table,
    b: Table,
    paired_seeds: bool = True,
    weight: str = "scenario",
    n_boot: int = 2000,
    rng: int | np.random.Generator = 0,
) -> np.ndarray:
    """The pigeonhole bootstrap distribution of the weighted difference in rate (Owen, 2007):
    each replicate draws the seeds (one draw for both controllers where ``paired_seeds``, else
    one per controller) and, independently, each scenario's episodes with replacement, and
    keeps every crossed cell; a seed draw is shared by the scenarios (one network met them all).
    Returns ``n_boot`` replicates (vectorised: resampling counts times the table)."""
    rng = np.random.default_rng(rng)
    a, b = as_tables(a), as_tables(b)
    w = weights(a, weight)
    sa, sb = a[0].shape[0], b[0].shape[0]
    ca = rng.multinomial(sa, np.full(sa, 1 / sa), n_boot).astype(float)  # (B, S) seed counts
    cb = ca if paired_seeds else rng.multinomial(sb, np.full(sb, 1 / sb), n_boot).astype(float)
    out = np.zeros(n_boot)
    for wk, x, y in zip(w, a, b):
        n = x.shape[1]
        ce = rng.multinomial(n, np.full(n, 1 / n), n_boot).astype(float)  # (B, N)
        ra = ((ca @ x) * ce).sum(1) / (sa * n)
        rb = ((cb @ y) * ce).sum(1) / (sb * n)
        out += wk * (ra - rb)
    return out
