"""Elementary functions of :class:`~pimpcs.verification.intervals.Iv` (value ranges and their
derivatives, outward): ``exp``, the sigmoid, ``tanh``, ``relu``, ``sin``, ``cos``, ``min`` /
``max``, and the ufunc tables :class:`Iv` dispatches numpy's calls through. Soundness: see
:mod:`.intervals` (monotone functions by their widened endpoint values; sine and cosine also by
the extrema an interval may contain)."""

from __future__ import annotations

from typing import Any

import numpy as np

from pimpcs.verification import intervals
from pimpcs.verification.intervals import Iv, widen_ulps


def iexp(x: Iv) -> Iv:
    with np.errstate(over="ignore"):
        lo, hi = widen_ulps(np.exp(x.lo), np.exp(x.hi))
    lo = np.maximum(lo, 0.0)
    return Iv(lo, hi, *x._d_scaled(lo, hi))


def sigmoid(x: Iv) -> Iv:
    """``1 / (1 + exp(-x))``: monotone, so the range is the endpoints' (each outward)."""
    e = iexp(-Iv(x.lo, x.hi))
    s = (e + 1.0).recip()
    lo, hi = np.clip(s.lo, 0.0, 1.0), np.clip(s.hi, 0.0, 1.0)
    if not x.has_d:
        return Iv(lo, hi)
    # sigma' = s (1 - s): largest (1/4) at 0, decreasing in |x|
    a, b = Iv(lo), Iv(hi)
    ga, gb = a * (1.0 - a), b * (1.0 - b)  # point enclosures at the two ends
    gl = np.maximum(np.minimum(ga.lo, gb.lo), 0.0)
    gh = np.where((x.lo <= 0) & (x.hi >= 0), 0.25, np.maximum(ga.hi, gb.hi))
    return Iv(lo, hi, *x._d_scaled(gl, np.minimum(gh, 0.25)))


def itanh(x: Iv) -> Iv:
    lo, hi = widen_ulps(np.tanh(x.lo), np.tanh(x.hi))
    lo, hi = np.clip(lo, -1.0, 1.0), np.clip(hi, -1.0, 1.0)
    if not x.has_d:
        return Iv(lo, hi)
    a, b = Iv(lo), Iv(hi)
    ga, gb = 1.0 - a.sqr(), 1.0 - b.sqr()  # tanh' = 1 - t^2: largest (1) at 0
    gl = np.maximum(np.minimum(ga.lo, gb.lo), 0.0)
    gh = np.where((x.lo <= 0) & (x.hi >= 0), 1.0, np.maximum(ga.hi, gb.hi))
    return Iv(lo, hi, *x._d_scaled(gl, np.minimum(gh, 1.0)))


def relu(x: Iv) -> Iv:
    lo, hi = np.maximum(x.lo, 0.0), np.maximum(x.hi, 0.0)
    if not x.has_d:
        return Iv(lo, hi)
    gl = np.where(x.lo > 0, 1.0, 0.0)
    gh = np.where(x.hi >= 0, 1.0, 0.0)
    return Iv(lo, hi, *x._d_scaled(gl, gh))


_SLACK = 1e-7  # a critical point this close (relative) to the interval counts as inside


def _contains(lo, hi, phase):
    """Whether ``[lo, hi]`` may contain a point ``phase + 2 k pi`` (conservative)."""
    two_pi = 2 * np.pi
    k = np.ceil((lo - phase) / two_pi - _SLACK)
    t = phase + two_pi * k
    tol = _SLACK * (1.0 + np.abs(lo) + np.abs(hi)) + 1e-12
    return t <= hi + tol


def _sin_range(lo, hi):
    big = ~((hi - lo < 6.0) & (np.abs(lo) < 1e6) & (np.abs(hi) < 1e6))
    sl, sh = np.sin(lo), np.sin(hi)
    rl, rh = widen_ulps(np.minimum(sl, sh), np.maximum(sl, sh))
    rh = np.where(_contains(lo, hi, np.pi / 2) | big, 1.0, rh)
    rl = np.where(_contains(lo, hi, -np.pi / 2) | big, -1.0, rl)
    return np.clip(rl, -1.0, 1.0), np.clip(rh, -1.0, 1.0)


def isin(x: Iv) -> Iv:
    lo, hi = _sin_range(x.lo, x.hi)
    if not x.has_d:
        return Iv(lo, hi)
    cl, ch = _cos_range(x.lo, x.hi)
    return Iv(lo, hi, *x._d_scaled(cl, ch))


def _cos_range(lo, hi):
    big = ~((hi - lo < 6.0) & (np.abs(lo) < 1e6) & (np.abs(hi) < 1e6))
    cl, ch = np.cos(lo), np.cos(hi)
    rl, rh = widen_ulps(np.minimum(cl, ch), np.maximum(cl, ch))
    rh = np.where(_contains(lo, hi, 0.0) | big, 1.0, rh)
    rl = np.where(_contains(lo, hi, np.pi) | big, -1.0, rl)
    return np.clip(rl, -1.0, 1.0), np.clip(rh, -1.0, 1.0)


def icos(x: Iv) -> Iv:
    lo, hi = _cos_range(x.lo, x.hi)
    if not x.has_d:
        return Iv(lo, hi)
    sl, sh = _sin_range(x.lo, x.hi)
    return Iv(lo, hi, *x._d_scaled(-sh, -sl))


def _minimum(a: Any, b: Any) -> Iv:
    return -_maximum(-Iv.lift(a), -Iv.lift(b))


def _maximum(a: Any, b: Any) -> Iv:
    a, b = Iv.lift(a), Iv.lift(b)
    lo, hi = np.maximum(a.lo, b.lo), np.maximum(a.hi, b.hi)
    if not (a.has_d or b.has_d):
        return Iv(lo, hi)
    # where one side wins for sure its gradient; else the hull of both (Clarke)
    n = (a.dl if a.has_d else b.dl).shape[-1]
    z = np.zeros((*np.broadcast_shapes(a.shape, b.shape), n))
    adl, adh = (a.dl, a.dh) if a.has_d else (z, z)
    bdl, bdh = (b.dl, b.dh) if b.has_d else (z, z)
    aw = (a.lo >= b.hi)[..., None]
    bw = (b.lo >= a.hi)[..., None]
    dl = np.where(aw, adl, np.where(bw, bdl, np.minimum(adl, bdl)))
    dh = np.where(aw, adh, np.where(bw, bdh, np.maximum(adh, bdh)))
    return Iv(lo, hi, dl, dh)


_BINARY = {
    "add": lambda a, b: Iv.lift(a) + b,
    "subtract": lambda a, b: Iv.lift(a) - b,
    "multiply": lambda a, b: Iv.lift(a) * b,
    "true_divide": lambda a, b: Iv.lift(a) / b,
    "divide": lambda a, b: Iv.lift(a) / b,
    "maximum": _maximum,
    "minimum": _minimum,
}
_UNARY = {
    "negative": lambda a: -a,
    "sin": isin,
    "cos": icos,
    "exp": iexp,
    "tanh": itanh,
    "square": lambda a: a.sqr(),
}


__all__ = ["icos", "iexp", "isin", "itanh", "relu", "sigmoid"]

intervals.UFUNCS_UNARY.update(_UNARY)
intervals.UFUNCS_BINARY.update(_BINARY)
