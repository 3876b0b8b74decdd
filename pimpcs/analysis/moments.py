"""The method of moments of the crossed (seeds, episodes) design that
:mod:`pimpcs.analysis.inference` tests with: the outcome tables, the scenarios' weights, the
exact difference in rate and the estimate's variance in seed, episode and cell parts (the
ANOVA mean squares of a two-way table without replication, each component truncated at 0).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

Table = np.ndarray | Sequence[np.ndarray] | Mapping[str, np.ndarray]


def as_tables(x: Table) -> list[np.ndarray]:
    """One or several (seeds, episodes) 0/1 tables as a list of int arrays."""
    if isinstance(x, Mapping):
        x = list(x.values())
    elif isinstance(x, np.ndarray) and x.ndim == 2:
        x = [x]
    out = []
    for t in x:
        t = np.asarray(t)
        if t.ndim != 2:
            raise ValueError(f"outcomes must be (seeds, episodes) tables, got shape {t.shape}")
        if not np.isin(t, (0, 1)).all():
            raise ValueError("outcomes must be 0/1")
        out.append(t.astype(np.int64))
    return out


def jeffreys_var(t: np.ndarray) -> float:
    """Binomial variance of a table's rate smoothed to ``(x + 1/2) / (n + 1)``: > 0 always."""
    r = (t.sum() + 0.5) / (t.size + 1)
    return float(r * (1 - r))


def sample_var(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Sample variance (ddof 1), exactly 0 where the values are equal (no rounding residue)."""
    x = np.asarray(x, float)
    v = np.var(x, axis=axis, ddof=1)
    return np.where((x == np.take(x, [0], axis=axis)).all(axis=axis), 0.0, v)


def resid_ms(t: np.ndarray) -> float:
    """Interaction (residual) mean square of a two-way table without replication."""
    s, n = t.shape
    if s < 2 or n < 2:
        return math.nan
    r = t - t.mean(1, keepdims=True) - t.mean(0, keepdims=True) + t.mean()
    return float((r**2).sum() / ((s - 1) * (n - 1)))


def constant(t: np.ndarray) -> bool:
    """Every cell of the table alike."""
    return bool((t == t.flat[0]).all())


@dataclass(frozen=True)
class Parts:
    """The estimate's variance in parts: from the seeds, the episodes and the cells (observed,
    truncated moments), and the cell part with the binomial variances of the rates (the MDE's)."""

    seed: float
    episode: float
    cell: float
    cell_binomial: float
    degenerate: bool  # no estimable variance: differences constant within each scenario


def seed_term(tabs: list[np.ndarray], w: np.ndarray, nested: bool) -> tuple[float, float]:
    """``(var(seed means) / S, Q / S)`` for one controller (or the paired differences): the
    variance of the seeds' weighted rates over ``S``, and the part of it the cells explain
    (the interaction mean squares; nested episodes: the within-seed variances)."""
    s = tabs[0].shape[0]
    y = sum(wk * t.sum(1) / t.shape[1] for wk, t in zip(w, tabs))  # each seed's weighted rate
    vy = float(sample_var(np.asarray(y, float))) if s > 1 else math.nan
    if nested:  # within a seed, episodes and cells together
        q = sum(wk**2 * float(np.mean(sample_var(t, 1))) / t.shape[1] for wk, t in zip(w, tabs))
    else:
        q = sum(wk**2 * resid_ms(t) / t.shape[1] for wk, t in zip(w, tabs))
    return vy / s, q / s


def components(
    a: list[np.ndarray], b: list[np.ndarray], w: np.ndarray, paired: bool, shared: bool
) -> Parts:
    """The estimate's variance in seed, episode and cell parts (truncated moments)."""
    if paired:
        d = [x - y for x, y in zip(a, b)]
        degenerate = all(constant(t) for t in d)
        groups = [d]
    else:
        degenerate = all(constant(t) for t in a) and all(constant(t) for t in b)
        groups = [a, b]
    binom = []  # per group: sum_k w_k^2 v_k / (S N_k), v the binomial variance of its cells
    for g in groups:
        s = g[0].shape[0]
        if paired:
            v = [jeffreys_var(x) + jeffreys_var(y) for x, y in zip(a, b)]
        else:
            v = [jeffreys_var(t) for t in g]
        binom.append(sum(wk**2 * vk / (s * t.shape[1]) for wk, vk, t in zip(w, v, g)))
    if degenerate:
        return Parts(0.0, 0.0, 0.0, float(sum(binom)), True)
    seed = cell = 0.0
    for g in groups:
        vs, qs = seed_term(g, w, nested=not shared)
        seed += max(0.0, vs - qs)
        cell += qs
    episode = 0.0
    if shared:  # episode means of the difference, within each scenario
        for k, wk in enumerate(w):
            n = a[k].shape[1]
            c = a[k].mean(0) - b[k].mean(0)
            within = sum(resid_ms(g[k]) / g[k].shape[0] for g in groups)
            episode += wk**2 * max(0.0, float(sample_var(c)) - within) / n
    return Parts(seed, episode, cell, float(sum(binom)), False)


def weights(tabs: list[np.ndarray], weight: str) -> np.ndarray:
    """The scenarios' weights: each alike (``"scenario"``) or by its episodes (``"episode"``)."""
    n = np.array([t.shape[1] for t in tabs], float)
    if weight == "scenario":
        return np.full(len(tabs), 1 / len(tabs))
    if weight == "episode":
        return n / n.sum()
    raise ValueError(f"weight must be 'scenario' or 'episode', got {weight!r}")


def exact_weights(tabs: list[np.ndarray], weight: str) -> list[Fraction]:
    """:func:`weights` as exact fractions."""
    total = sum(t.shape[1] for t in tabs)
    if weight == "scenario":
        return [Fraction(1, len(tabs))] * len(tabs)
    return [Fraction(t.shape[1], total) for t in tabs]


def exact_difference(a: list[np.ndarray], b: list[np.ndarray], weight: str) -> Fraction:
    """The weighted difference in rate, exactly (the outcomes are integers)."""
    return sum(
        (wk * (Fraction(int(x.sum()), x.size) - Fraction(int(y.sum()), y.size))
         for wk, x, y in zip(exact_weights(a, weight), a, b)),
        Fraction(0),
    )  # fmt: skip


def at_same_bound(a: list[np.ndarray], b: list[np.ndarray]) -> list[bool]:
    """Per scenario: both controllers at the same bound (all 1 or all 0)."""
    out = []
    for x, y in zip(a, b):
        v = x.flat[0]
        out.append(bool(constant(x) and constant(y) and y.flat[0] == v))
    return out
