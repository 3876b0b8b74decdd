"""The second-order bound of the decrease that keeps the cancellation of ``V(F(s))`` against
``(1-alpha) V(s)``.

The mean-value form of ``g`` bounds ``[grad V(F)] - (1-alpha)[grad V]`` as two intervals whose
widths add up although the two gradients nearly cancel (``A'PA`` is close to ``P``), so its
error is ``~ 4 r'|P|r`` where the true variation is ``~ 0.05 r'Pr``. Here instead, over a box
``m + d``, ``|d| <= r``, with ``J`` any float matrix (the Jacobian at ``m``):

``F(m + d) = f + J d + E``, ``E`` in ``[F(m)] - f + ([dF/ds](box) - J) d + [dF/ddelta](box) delta``

(the mean-value theorem per component, intervals), so with ``y = f + J d``

``g = [V(f) - (1-alpha) V(m)] + b'd + d'(J'PJ - (1-alpha)P) d + 2 y'PE + E'PE``,
``b = 2 (J'Pf - (1-alpha) P m)``.

The constant and ``b`` are point enclosures; ``|b'd| <= |b|'r``; the quadratic is split as
``d'M_A d + d'(J'PJ - A'PA) d`` with ``A`` the loop's Jacobian at its centre and
``M_A = A'PA - (1-alpha)P`` certified negative semidefinite once (:func:`certify_nsd`), so it
contributes at most 0 and the rest at most ``r'|J'PJ - A'PA| r``; the last two terms by
intervals. Every quantity is an outward-rounded interval of :mod:`.intervals`.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from pimpcs.verification.intervals import Iv, up


def _sym(M: Iv) -> Iv:
    """The symmetric part ``(M + M')/2`` (what a quadratic form sees), outward rounded."""
    return (M + Iv(np.swapaxes(M.lo, -1, -2), np.swapaxes(M.hi, -1, -2))) * 0.5


def certify_nsd(M: Iv) -> bool:
    """Whether every symmetric matrix in the interval matrix ``M`` (n, n) is negative
    semidefinite: a congruence ``C = Q'MQ`` with ``Q`` the float eigenvectors of the midpoint
    (invertible: ``||Q'Q - I||_inf < 1``, Sylvester's law of inertia keeps the signs), then
    Gershgorin discs of ``C`` all in ``(-inf, 0]``. Sound, possibly conservative."""
    n = M.lo.shape[0]
    mid = 0.5 * (M.lo + M.hi)
    _, Q = np.linalg.eigh(0.5 * (mid + mid.T))
    QtQ = Iv(Q.T).contract(Q, "ik,kj->ij", n) - np.eye(n)
    if not (np.abs(QtQ.mag()).sum(1).max() < 0.5):
        return False
    C = Iv(M.lo, M.hi).contract(Q, "ik,kj->ij", n)  # M Q
    C = Iv(C.lo.T, C.hi.T).contract(Q, "ik,kj->ij", n)  # (MQ)' Q = Q'M'Q, M symmetric
    off = C.mag().copy()
    np.fill_diagonal(off, 0.0)
    return bool((up(np.diag(C.hi) + off.sum(1)) <= 0).all())


@lru_cache(maxsize=32)
def _global(key: bytes, n: int, alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    A, P = (
        np.frombuffer(key[: 8 * n * n]).reshape(n, n),
        np.frombuffer(key[8 * n * n :]).reshape(n, n),
    )
    AtPA = Iv(A.T).contract(P, "ik,kj->ij", n).contract(A, "ik,kj->ij", n)
    MA = _sym(AtPA - Iv(P) * (1.0 - alpha))
    return AtPA.lo, AtPA.hi, A, certify_nsd(MA)


def global_part(A: np.ndarray, P: np.ndarray, alpha: float) -> tuple[Iv, bool]:
    """``[A'PA]`` and whether ``A'PA - (1-alpha)P`` is certified NSD (cached)."""
    n = P.shape[0]
    key = np.ascontiguousarray(A, float).tobytes() + np.ascontiguousarray(P, float).tobytes()
    lo, hi, _, ok = _global(key, n, float(alpha))
    return Iv(lo, hi), ok


def second_order_upper(
    P: np.ndarray,
    alpha: float,
    m: np.ndarray,
    r: np.ndarray,
    Fm: Iv,
    Jm: np.ndarray,
    JX: Iv,
    dev: Iv,
    A: np.ndarray,
) -> np.ndarray:
    """(B,) sound upper bounds of ``g`` over the boxes ``m +- r`` (see the module docstring).

    ``Fm`` (B, n) encloses ``F(m)``; ``Jm`` (B, n, n) floats; ``JX`` (B, n, n + nu) encloses
    ``d F / d(s, delta)`` over the box; ``dev`` (B, n + nu) the deviations ``(d, delta)``."""
    B, n = m.shape
    f = 0.5 * Fm.lo + 0.5 * Fm.hi
    Jpad = np.concatenate([Jm, np.zeros((B, n, JX.lo.shape[-1] - n))], -1)
    Ed = Iv(JX.lo, JX.hi) - Jpad
    E = _sum_last(Ed * Iv(dev.lo[:, None, :], dev.hi[:, None, :]))
    E = E + (Fm - f)
    If, Im = Iv(f), Iv(m)
    c0 = _quad(If, P) - _quad(Im, P) * (1.0 - alpha)
    Pf, Pm = If @ P, Im @ P
    JtPf = Pf.contract(Jm, "bk,bkj->bj", n)
    b = (JtPf - Pm * (1.0 - alpha)) * 2.0
    t1 = up((b.mag() * r).sum(-1) * (1 + 4 * (n + 2) * 2.0**-53))
    JtP = Iv(np.swapaxes(Jm, 1, 2)) @ P
    JtPJ = JtP.contract(Jm, "bjk,bkl->bjl", n)
    AtPA, nsd = global_part(A, P, alpha)
    # certified NSD: d'(A'PA - (1-alpha)P)d <= 0, the rest is J'PJ - A'PA; else all of it
    Q = JtPJ - Iv(AtPA.lo, AtPA.hi) if nsd else JtPJ - Iv(P) * (1.0 - alpha)
    t2 = up(np.einsum("bj,bjl,bl->b", r, Q.mag(), r) * (1 + 4 * (n * n + 2) * 2.0**-53))
    Y = If + Iv(dev.lo[:, :n], dev.hi[:, :n]).contract(Jm, "bj,bij->bi", n)
    cross = _sum_last((Y @ P) * E) * 2.0
    ee = _quad(E, P)
    total = c0.hi
    for t in (t1, t2, cross.hi, ee.hi):
        total = up(total + t)
    return np.where(np.isfinite(total), total, np.inf)


def _sum_last(x: Iv) -> Iv:
    out = x[..., 0]
    for i in range(1, x.shape[-1]):
        out = out + x[..., i]
    return out


def _quad(x: Iv, P: np.ndarray) -> Iv:
    return _sum_last(x * (x @ P))


@lru_cache(maxsize=32)
def _mu(key: bytes, n: int, alpha: float) -> float:
    k = n * n
    A = np.frombuffer(key[: 8 * k]).reshape(n, n)
    P = np.frombuffer(key[8 * k : 16 * k]).reshape(n, n)
    rest = key[16 * k :]
    AtPA = Iv(A.T).contract(P, "ik,kj->ij", n).contract(A, "ik,kj->ij", n)
    if rest:  # V in frame coordinates: T'PT = I + [-R, R]
        R = np.frombuffer(rest).reshape(n, n)
        P2 = Iv(np.eye(n) - R, np.eye(n) + R)
    else:
        P2 = Iv(P)

    def ok(mu: float) -> bool:
        return certify_nsd(_sym(AtPA - P2 * (1.0 - alpha - mu)))

    if not ok(0.0):
        return -1.0
    lo, hi = 0.0, 1.0 - alpha
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def certified_margin(A: np.ndarray, P: np.ndarray, alpha: float, frame=None) -> float:
    """The largest ``mu`` (bisection, 30 steps) with ``A'PA - (1-alpha-mu) P2`` certified NSD
    (``P2 = P``, or ``T'PT`` of a frame, where ``A`` maps frame coordinates to ``z``), i.e.
    ``V(Aw) <= (1-alpha-mu) V(w)`` for every ``w``; -1 if not even ``mu = 0`` is."""
    n = P.shape[0]
    key = np.ascontiguousarray(A, float).tobytes() + np.ascontiguousarray(P, float).tobytes()
    if frame is not None:
        key += np.ascontiguousarray(frame.pw_rad, float).tobytes()
    return _mu(key, n, float(alpha))


def linearised_upper(
    P: np.ndarray,
    alpha: float,
    lo: np.ndarray,
    m: np.ndarray,
    hi: np.ndarray,
    v_lo: np.ndarray,
    v_hi: np.ndarray,
    Fm: Iv,
    JX: Iv,
    dev: Iv,
    A: np.ndarray,
    frame=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Upper bounds over the boxes of ``g`` and of ``V(F)`` from ``F(s) = A s + N(s)``:
    ``g <= -mu V(s) + 2 (As)'P N(s) + N'PN`` with ``mu`` :func:`certified_margin` and ``N``
    enclosed by ``N(m) + ([dF/ds](box) - A) d + [dF/ddelta](box) delta`` (mean value). The
    remainder is ``O(|s| r)``: near the centre whole shells fit in a few boxes."""
    B, n = m.shape
    mu = certified_margin(A, P, alpha, frame)
    if mu < 0:
        inf = np.full(B, np.inf)
        return inf, inf
    Apad = np.concatenate([A, np.zeros((n, JX.lo.shape[-1] - n))], -1)
    Nm = Fm - Iv(m) @ A.T
    Nd = Iv(JX.lo, JX.hi) - Apad
    N = Nm + _sum_last(Nd * Iv(dev.lo[:, None, :], dev.hi[:, None, :]))
    AX = Iv(lo, hi) @ A.T
    rem = _sum_last((AX @ P) * N) * 2.0 + _quad(N, P)
    g = up(-mu * v_lo + rem.hi)
    vf = up(up((1.0 - alpha - mu) * v_hi) + rem.hi)
    return np.where(np.isfinite(g), g, np.inf), np.where(np.isfinite(vf), vf, np.inf)


__all__ = [
    "certified_margin",
    "certify_nsd",
    "global_part",
    "linearised_upper",
    "second_order_upper",
]
