"""Vectorised interval arithmetic with outward rounding, and its first-order (forward-mode) AD.

An :class:`Iv` is a batch of intervals ``[lo, hi]`` (numpy float64 arrays of one shape ``S``)
and, optionally, enclosures of their derivatives with respect to ``n`` inputs (arrays of shape
``S + (n,)``): the derivative part of a value computed from boxes ``X`` encloses the gradient
at every point of ``X``, which gives the mean-value (centred) form of :mod:`.enclosure`.

Soundness in floating point: every result is computed with numpy's IEEE-754 round-to-nearest
arithmetic and then moved one ulp outward (``np.nextafter`` toward -inf for lower bounds, +inf
for upper bounds). Round-to-nearest errs by at most half an ulp, so the widened bound encloses
the exact real result of the operation applied to any reals inside the operands (also for
subnormals; an overflow gives an infinite bound, a NaN becomes the whole line). Matrix
products with exact float matrices use midpoint-radius form with Higham's a priori bound
``|fl(sum) - sum| <= gamma_k sum |x_i y_i|`` (any summation order, with or without FMA), doubled
for the rounding of the bound itself. ``exp``, ``tanh``, ``sin``, ``cos`` of numpy are not
correctly rounded: their endpoint values are widened by :data:`TRANSCENDENTAL_ULPS` ulps
(glibc documents at most 1-2 ulps for double ``exp``/``sin``/``cos``/``tanh`` on x86-64,
numpy's SIMD (SVML) paths at most 4), and the range over an interval follows from
monotonicity (exp, tanh, sigmoid) or from the extrema a sine contains, tested with a slack so a
critical point near an endpoint counts as inside.

The class speaks numpy's protocols (``__array_ufunc__`` for ``+ - * / sin cos exp tanh``,
``__array_function__`` for ``stack``/``clip``), so a plant's vector field written with
:func:`pimpcs.systems.base.backend` evaluates on it unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np

TRANSCENDENTAL_ULPS = 16  # widening of numpy's exp/sin/cos/tanh endpoint values (see above)
U64 = 2.0**-53  # unit roundoff of float64
_TINY = 2.0**-1022  # absolute slack for underflow in the a priori bounds
_INF = np.inf


_REL = 2.0**-51  # outward step: 4x the largest relative rounding error of one operation


def down(x: Any) -> np.ndarray:
    """A float below every real that rounds to ``x`` (one round-to-nearest result).

    ``x - (|x| 2^-51 + 2^-1022)``: the exact real ``r`` rounded to ``x`` has
    ``|x - r| <= |x| 2^-53 + 2^-1075``; the subtraction's own rounding moves the result up by
    at most ``|x| 2^-52`` more, so it stays below ``r``. (Cheaper than ``np.nextafter``.) An
    infinite ``x`` stays infinite or becomes NaN, which :func:`_fix` turns into the whole line.
    """
    return x - (np.abs(x) * _REL + _TINY)


def up(x: Any) -> np.ndarray:
    """A float above every real that rounds to ``x`` (see :func:`down`)."""
    return x + (np.abs(x) * _REL + _TINY)


def _fix(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NaN bounds (inf - inf, 0 * inf) become the whole line: never a false enclosure."""
    return np.fmax(lo, -_INF), np.fmin(hi, _INF)


def r_add(al, ah, bl, bh):
    return _fix(down(al + bl), up(ah + bh))


def r_sub(al, ah, bl, bh):
    return _fix(down(al - bh), up(ah - bl))


def r_mul(al, ah, bl, bh):
    p1, p2, p3, p4 = al * bl, al * bh, ah * bl, ah * bh
    lo = np.minimum(np.minimum(p1, p2), np.minimum(p3, p4))
    hi = np.maximum(np.maximum(p1, p2), np.maximum(p3, p4))
    return _fix(down(lo), up(hi))


def r_recip(bl, bh):
    ok = (bl > 0) | (bh < 0)
    with np.errstate(divide="ignore"):
        lo, hi = down(1.0 / bh), up(1.0 / bl)
    return np.where(ok, lo, -_INF), np.where(ok, hi, _INF)


def r_scale(al, ah, c):
    """``[al, ah] * c`` for exact float constants ``c`` (broadcast)."""
    c = np.asarray(c, dtype=float)
    p, q = al * c, ah * c
    return _fix(down(np.minimum(p, q)), up(np.maximum(p, q)))


def widen_ulps(lo, hi, k: int = TRANSCENDENTAL_ULPS):
    """Move both bounds ``k`` ulps (of their own magnitude) outward, then one more."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    with np.errstate(invalid="ignore"):
        return _fix(down(lo - k * np.spacing(np.abs(lo))), up(hi + k * np.spacing(np.abs(hi))))


def mid_rad(lo, hi):
    """``m, r`` with ``[m - r, m + r]`` containing ``[lo, hi]`` (r rounded up)."""
    m = 0.5 * lo + 0.5 * hi
    m = np.where(np.isfinite(m), m, 0.0)
    r = up(np.maximum(up(hi - m), up(m - lo)))
    return m, r


def r_matvec(lo, hi, M, eq: str, k: int | None = None):
    """``einsum(eq, x, M)`` for interval ``x`` and exact float ``M`` contracting ``k`` terms
    (default ``M.shape[0]``): midpoint-radius with an a priori bound on the float error of both
    products."""
    m, r = mid_rad(lo, hi)
    A = np.abs(M)
    c = np.einsum(eq, m, M)
    rad = np.einsum(eq, r, A)
    mag = np.einsum(eq, np.abs(m), A) + rad  # >= the sum of |terms| of both products
    k = (M.shape[0] if k is None else k) + 2
    err = 2.0 * (2 * k * U64 * mag + k * _TINY)  # gamma_k (k u < 0.01) with 2x slack
    tot = up(up(rad + err) * (1 + 4 * U64))
    return _fix(down(c - tot), up(c + tot))


# numpy's ufuncs on an Iv, by name: filled by :mod:`.elementary` (exp, sin, ...) when it is
# imported (the package imports it), so this module needs nothing from it
UFUNCS_UNARY: dict[str, Any] = {}
UFUNCS_BINARY: dict[str, Any] = {}


class Iv:
    """A batch of intervals (and optionally enclosures of their gradients)."""

    __slots__ = ("lo", "hi", "dl", "dh")
    __array_priority__ = 1000

    def __init__(self, lo, hi=None, dl=None, dh=None):
        self.lo = np.asarray(lo, dtype=float)
        self.hi = self.lo if hi is None else np.asarray(hi, dtype=float)
        self.dl, self.dh = dl, dh

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def inputs(cls, lo: np.ndarray, hi: np.ndarray) -> Iv:
        """Boxes ``(B, n)`` as the independent variables (gradient: the identity)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        n = lo.shape[-1]
        eye = np.broadcast_to(np.eye(n), (*lo.shape, n)).copy()
        return cls(lo, hi, eye, eye.copy())

    @property
    def has_d(self) -> bool:
        return self.dl is not None

    @property
    def shape(self) -> tuple[int, ...]:
        return self.lo.shape

    @property
    def ndim(self) -> int:
        return self.lo.ndim

    def mid(self) -> np.ndarray:
        return 0.5 * self.lo + 0.5 * self.hi

    def mag(self) -> np.ndarray:
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    def __repr__(self) -> str:
        return f"Iv(lo={self.lo!r}, hi={self.hi!r}, d={'yes' if self.has_d else 'no'})"

    # ---- helpers ------------------------------------------------------------------------
    @staticmethod
    def lift(x: Any) -> Iv:
        return x if isinstance(x, Iv) else Iv(np.asarray(x, float))

    def _d_scaled(self, gl, gh):
        """The gradient times an interval factor ``[gl, gh]`` of the value's shape."""
        if not self.has_d:
            return None, None
        return r_mul(self.dl, self.dh, gl[..., None], gh[..., None])

    # ---- arithmetic ---------------------------------------------------------------------
    def __neg__(self) -> Iv:
        return Iv(
            -self.hi,
            -self.lo,
            None if self.dl is None else -self.dh,
            None if self.dl is None else -self.dl,
        )

    def __add__(self, o: Any) -> Iv:
        if not isinstance(o, Iv):
            c = np.asarray(o, float)
            return Iv(*r_add(self.lo, self.hi, c, c), self.dl, self.dh)
        lo, hi = r_add(self.lo, self.hi, o.lo, o.hi)
        return Iv(lo, hi, *_dsum(self, o, 1))

    __radd__ = __add__

    def __sub__(self, o: Any) -> Iv:
        return self + (-Iv.lift(o))

    def __rsub__(self, o: Any) -> Iv:
        return (-self) + o

    def __mul__(self, o: Any) -> Iv:
        if not isinstance(o, Iv):
            c = np.asarray(o, float)
            lo, hi = r_scale(self.lo, self.hi, c)
            if not self.has_d:
                return Iv(lo, hi)
            return Iv(lo, hi, *r_scale(self.dl, self.dh, c[..., None] if c.ndim else c))
        lo, hi = r_mul(self.lo, self.hi, o.lo, o.hi)
        if not (self.has_d or o.has_d):
            return Iv(lo, hi)
        a = o._d_scaled(self.lo, self.hi)  # self * o'
        b = self._d_scaled(o.lo, o.hi)  # o * self'
        return Iv(lo, hi, *_add_opt(a, b))

    __rmul__ = __mul__

    def recip(self) -> Iv:
        lo, hi = r_recip(self.lo, self.hi)
        if not self.has_d:
            return Iv(lo, hi)
        ql, qh = r_mul(lo, hi, lo, hi)  # d(1/x) = -(1/x)^2 dx
        ql = np.maximum(ql, 0.0)
        return Iv(lo, hi, *self._d_scaled(-qh, -ql))

    def __truediv__(self, o: Any) -> Iv:
        if not isinstance(o, Iv):
            return self * Iv.lift(o).recip()
        return self * o.recip()

    def __rtruediv__(self, o: Any) -> Iv:
        return self.recip() * o

    def sqr(self) -> Iv:
        lo, hi = r_mul(self.lo, self.hi, self.lo, self.hi)
        zero = (self.lo <= 0) & (self.hi >= 0)
        lo = np.where(zero, 0.0, np.maximum(lo, 0.0))
        return Iv(lo, hi, *self._d_scaled(*r_scale(self.lo, self.hi, 2.0)))

    def __pow__(self, k: int) -> Iv:
        if k == 2:
            return self.sqr()
        if isinstance(k, int) and k >= 1:
            out = self
            for _ in range(k - 1):
                out = out * self
            return out
        raise NotImplementedError("Iv ** k: only positive integer powers")

    def __matmul__(self, M: Any) -> Iv:
        """``x @ M`` for an exact float matrix ``M`` (k, m) (a row vector batch ``x`` (..., k))."""
        M = np.asarray(M, float)
        lo, hi = r_matvec(self.lo, self.hi, M, "...k,km->...m")
        if not self.has_d:
            return Iv(lo, hi)
        dl, dh = r_matvec(self.dl, self.dh, M, "...kn,km->...mn")
        return Iv(lo, hi, dl, dh)

    def contract(self, M: np.ndarray, eq: str, k: int) -> Iv:
        """``einsum(eq, x, M)`` of the value with an exact float array ``M`` (``k`` terms)."""
        return Iv(*r_matvec(self.lo, self.hi, np.asarray(M, float), eq, k))

    # ---- indexing / stacking (what the plants' ``backend`` helpers use) -------------------
    def __getitem__(self, key: Any) -> Iv:
        if not self.has_d:
            return Iv(self.lo[key], self.hi[key])
        k = key if isinstance(key, tuple) else (key,)
        dk = k + (slice(None),) if any(x is Ellipsis for x in k) else k
        return Iv(self.lo[key], self.hi[key], self.dl[dk], self.dh[dk])

    def intersect(self, o: Iv) -> Iv:
        """The value ranges intersected (both are enclosures); the gradient kept."""
        return Iv(np.maximum(self.lo, o.lo), np.minimum(self.hi, o.hi), self.dl, self.dh)

    # ---- numpy protocols ----------------------------------------------------------------
    def __array_ufunc__(self, ufunc, method, *args, **kwargs):
        if method != "__call__" or kwargs.get("out") is not None:
            return NotImplemented
        name = ufunc.__name__
        if name in UFUNCS_BINARY:
            a, b = args
            return UFUNCS_BINARY[name](a, b)
        if name in UFUNCS_UNARY and len(args) == 1:
            return UFUNCS_UNARY[name](args[0])
        return NotImplemented

    def __array_function__(self, func, types, args, kwargs):
        if func is np.stack:
            return stack(*args, **kwargs)
        if func is np.clip:
            return clip(*args, **kwargs)
        return NotImplemented


def _add_opt(a, b):
    if a[0] is None:
        return b
    if b[0] is None:
        return a
    return r_add(a[0], a[1], b[0], b[1])


def _dsum(a: Iv, b: Iv, sign: int):
    x = (a.dl, a.dh)
    y = (b.dl, b.dh) if sign > 0 else ((None, None) if b.dl is None else (-b.dh, -b.dl))
    return _add_opt(x, y)


def stack(xs, axis: int = 0) -> Iv:
    xs = [Iv.lift(x) for x in xs]
    nd = xs[0].ndim + 1
    ax = axis % nd
    lo = np.stack([x.lo for x in xs], ax)
    hi = np.stack([x.hi for x in xs], ax)
    if not any(x.has_d for x in xs):
        return Iv(lo, hi)
    n = next(x.dl.shape[-1] for x in xs if x.has_d)
    z = [np.zeros((*np.broadcast_shapes(*(x.shape for x in xs)), n))]

    def dd(x, w):
        return getattr(x, w) if x.has_d else z[0]

    return Iv(
        lo, hi, np.stack([dd(x, "dl") for x in xs], ax), np.stack([dd(x, "dh") for x in xs], ax)
    )


def clip(x: Iv, lo: Any, hi: Any, **_: Any) -> Iv:
    """``clip`` is monotone; its derivative is 1 inside, 0 outside, ``[0, 1]`` on a bound (an
    enclosure of the Clarke gradient: the mean-value form stays valid, see the docs)."""
    lo = np.nan_to_num(np.asarray(lo, float), neginf=-_INF)
    hi = np.nan_to_num(np.asarray(hi, float), posinf=_INF)
    vl, vh = np.clip(x.lo, lo, hi), np.clip(x.hi, lo, hi)
    if not x.has_d:
        return Iv(vl, vh)
    inside = (x.lo >= lo) & (x.hi <= hi)
    outside = (x.hi < lo) | (x.lo > hi)
    gh = np.where(outside, 0.0, 1.0)
    gl = np.where(inside, 1.0, 0.0)
    return Iv(vl, vh, *x._d_scaled(gl, gh))


__all__ = ["Iv", "TRANSCENDENTAL_ULPS", "clip", "down", "stack", "up"]
