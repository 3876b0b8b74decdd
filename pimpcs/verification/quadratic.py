"""The quadratic ``V(s) = s'Ps`` over numpy, torch and intervals, and its sound bounds over boxes
(shared by the closed loop's enclosure and the whitened frame)."""

from __future__ import annotations

from typing import Any

import numpy as np

from pimpcs.verification.intervals import U64, Iv


def quad(x: Any, P: np.ndarray) -> Any:
    """``x' P x`` over the last axis for numpy, torch or :class:`Iv` (value and gradient)."""
    if isinstance(x, Iv):
        return _sum_last(x * (x @ P))
    if type(x).__module__.startswith("torch"):
        # torch is imported where used: importing this module does not load it (docs/development.md,
        # Imports)
        import torch

        return ((x @ torch.as_tensor(P, dtype=x.dtype)) * x).sum(-1)
    return ((x @ P) * x).sum(-1)


def _sum_last(x: Iv) -> Iv:
    out = x[..., 0]
    for i in range(1, x.shape[-1]):
        out = out + x[..., i]
    return out


def v_bounds(lo: np.ndarray, hi: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sound ``[min, max]`` of ``V(s) = s'Ps`` over boxes (B, n): the exact expansion around
    the centre ``m``, ``V = V(m) + 2 (Pm)'d + d'Pd`` with ``|d| <= r``, bounded by intervals
    (``d'Pd >= 0`` since ``P > 0``), intersected with the natural interval extension."""
    m, r = 0.5 * lo + 0.5 * hi, None
    M = Iv(m)
    r = np.maximum(np.nextafter(hi - m, np.inf), np.nextafter(m - lo, np.inf))
    vm = quad(M, P)
    g = M @ (2.0 * P)  # exact: 2P is a power-of-two scaling
    lin = np.nextafter((g.mag() * r).sum(-1) * (1 + 4 * (lo.shape[-1] + 2) * U64), np.inf)
    D = Iv(-r, r)
    qd = quad(D, P)
    lo_c = np.nextafter(vm.lo - lin, -np.inf)
    hi_c = np.nextafter(np.nextafter(vm.hi + lin, np.inf) + qd.hi, np.inf)
    nat = quad(Iv(lo, hi), P)
    return np.maximum(np.maximum(lo_c, nat.lo), 0.0), np.minimum(hi_c, nat.hi)


__all__ = ["quad", "v_bounds"]
