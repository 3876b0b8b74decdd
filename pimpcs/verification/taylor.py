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

from pimpcs.verification.intervals import Iv, down, up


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
    frame=None,
) -> np.ndarray:
    """(B,) sound upper bounds of ``g`` over the boxes ``m +- r`` (see the module docstring).

    ``Fm`` (B, n) encloses ``F(m)``; ``Jm`` (B, n, n) floats; ``JX`` (B, n, n + nu) encloses
    ``d F / d(s, delta)`` over the box; ``dev`` (B, n + nu) the deviations ``(d, delta)``.
    With a ``frame`` (:class:`.frame.Frame`) the boxes are in whitened coordinates ``w``
    (``z = T w``): ``m``, ``r``, the derivatives and ``A`` (then ``dF/dz(0) T``) are in ``w``,
    ``V(z) = w'(T'PT)w`` with ``T'PT`` enclosed through ``T m`` and ``P`` (no ``T'PT``
    is assumed), and ``A'PA - (1-alpha) T'PT`` is certified NSD by
    :func:`certified_margin` (``mu >= 0``)."""
    B, n = m.shape
    f = 0.5 * Fm.lo + 0.5 * Fm.hi
    Jpad = np.concatenate([Jm, np.zeros((B, n, JX.lo.shape[-1] - n))], -1)
    Ed = Iv(JX.lo, JX.hi) - Jpad
    E = _sum_last(Ed * Iv(dev.lo[:, None, :], dev.hi[:, None, :]))
    E = E + (Fm - f)
    If, Im = Iv(f), Iv(m)
    Zm = Im if frame is None else Im @ frame.T.T  # T m
    c0 = _quad(If, P) - _quad(Zm, P) * (1.0 - alpha)
    Pf, Pm = If @ P, Zm @ P
    if frame is not None:  # the gradient of V(T w) at m: 2 T'P(T m)
        Pm = Pm @ frame.T
    JtPf = Pf.contract(Jm, "bk,bkj->bj", n)
    b = (JtPf - Pm * (1.0 - alpha)) * 2.0
    t1 = up((b.mag() * r).sum(-1) * (1 + 4 * (n + 2) * 2.0**-53))
    JtP = Iv(np.swapaxes(Jm, 1, 2)) @ P
    JtPJ = JtP.contract(Jm, "bjk,bkl->bjl", n)
    if frame is None:
        AtPA, nsd = global_part(A, P, alpha)
        P2 = Iv(P)
    else:
        AtPA = Iv(A.T).contract(P, "ik,kj->ij", n).contract(A, "ik,kj->ij", n)
        nsd = certified_margin(A, P, alpha, frame) >= 0
        P2 = Iv(np.eye(n) - frame.pw_rad, np.eye(n) + frame.pw_rad)  # T'PT
    # certified NSD: d'(A'PA - (1-alpha)P)d <= 0, the rest is J'PJ - A'PA; else all of it
    Q = JtPJ - Iv(AtPA.lo, AtPA.hi) if nsd else JtPJ - P2 * (1.0 - alpha)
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


def _forms(key: bytes, n: int) -> tuple[Iv, Iv]:
    """``(A'PA, P2)`` in intervals from a cache key ``A | P [| R]`` (float64 bytes): ``P2`` is
    ``P``, or in frame coordinates ``T'PT = I + [-R, R]``."""
    k = n * n
    A = np.frombuffer(key[: 8 * k]).reshape(n, n)
    P = np.frombuffer(key[8 * k : 16 * k]).reshape(n, n)
    rest = key[16 * k :]
    AtPA = Iv(A.T).contract(P, "ik,kj->ij", n).contract(A, "ik,kj->ij", n)
    if rest:
        R = np.frombuffer(rest).reshape(n, n)
        return AtPA, Iv(np.eye(n) - R, np.eye(n) + R)
    return AtPA, Iv(P)


@lru_cache(maxsize=32)
def _mu(key: bytes, n: int, alpha: float) -> float:
    AtPA, P2 = _forms(key, n)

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
    ``g = [V(As) - (1-alpha) V(s)] + 2 (As)'P N(s) + N'PN``.

    The linear part is at most ``-mu V(s)`` (``mu`` :func:`certified_margin`) and at most
    :func:`quadratic_upper` (its range over the box in the directions of ``A``'s modes: fast
    modes decrease much more than ``mu``). ``N`` is enclosed by the mean value theorem,
    ``N(s) = N(m) + D (d, delta)`` with ``D`` inside ``[dF/d(s, delta)](box) - [A, 0]``;
    the cross term is the smaller of the interval product and of its centred expansion
    (:func:`_cross_centred`: the parts linear in ``d`` as exact linear ranges). The
    remainder is ``O(|s| r)``: near the centre whole shells fit in a few boxes."""
    B, n = m.shape
    mu = certified_margin(A, P, alpha, frame)
    if mu < 0:
        inf = np.full(B, np.inf)
        return inf, inf
    Apad = np.concatenate([A, np.zeros((n, JX.lo.shape[-1] - n))], -1)
    Nm = Fm - Iv(m) @ A.T
    Nd = Iv(JX.lo, JX.hi) - Apad
    E = _sum_last(Nd * Iv(dev.lo[:, None, :], dev.hi[:, None, :]))
    N = Nm + E
    AX = Iv(lo, hi) @ A.T
    nn = _quad(N, P).hi
    rem = up(_sum_last((AX @ P) * N).hi * 2.0 + nn)
    rem = np.minimum(rem, up(_cross_centred(P, m, Nm, Nd, E, dev, A) + nn))
    g = np.minimum(up(-mu * v_lo + rem), up(quadratic_upper(A, P, alpha, frame, lo, hi) + rem))
    vf = up(up((1.0 - alpha - mu) * v_hi) + rem)
    return np.where(np.isfinite(g), g, np.inf), np.where(np.isfinite(vf), vf, np.inf)


def _cross_centred(
    P: np.ndarray, m: np.ndarray, Nm: Iv, Nd: Iv, E: Iv, dev: Iv, A: np.ndarray
) -> np.ndarray:
    """(B,) an upper bound of ``2 (A s)'P N(s)`` over the boxes ``s = m + d``, ``N(s) = N(m) +
    D (d, delta)``, ``D`` in ``Nd``, ``E = [D (d, delta)]``: the sum of
    ``2 (Am)'P N(m)`` (a point, in intervals), ``2 (A'P N(m))'d`` (linear in ``d``: its
    exact range ``2 |A'P N(m)|' r``), ``2 ((Am)'P D) (d, delta)`` (the row ``(Am)'P D``
    enclosed first, then linear: ``2 |row|' r``) and ``2 (Ad)'P E`` (second order, in
    intervals). Every ``s`` in the box has its ``(d, delta, D)`` inside these enclosures."""
    B, n = m.shape
    nd = Nd.lo.shape[-1]
    r = np.maximum(dev.hi, -dev.lo)  # >= |(d, delta)|
    PAm = (Iv(m) @ A.T) @ P  # (P A m)', P symmetric
    t1 = _sum_last(PAm * Nm).hi
    b2 = (Nm @ P) @ A  # (A'P N(m))'
    t2 = up((b2.mag() * r[:, :n]).sum(-1) * (1 + 4 * (n + 2) * 2.0**-53))
    Pl = np.broadcast_to(PAm.lo[:, :, None], Nd.lo.shape)
    Ph = np.broadcast_to(PAm.hi[:, :, None], Nd.lo.shape)
    prod = Iv(Pl, Ph) * Nd  # (B, n, nd): (PAm)_i D_ik
    row = prod[:, 0, :]
    for i in range(1, n):
        row = row + prod[:, i, :]
    t3 = up((row.mag() * r).sum(-1) * (1 + 4 * (nd + 2) * 2.0**-53))
    Ad = Iv(dev.lo[:, :n], dev.hi[:, :n]) @ A.T
    t4 = _sum_last((Ad @ P) * E).hi
    total = up(up(up(t1 + t2) + t3) + t4) * 2.0
    return np.where(np.isfinite(total), total, np.inf)


@lru_cache(maxsize=32)
def _sqrt_form(key: bytes, n: int, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """``(L, |Delta|)`` with ``-(A'PA - (1-alpha) P2) = L'L + Delta`` (symmetric parts): ``L``
    a float square root of the midpoint (its eigen-decomposition), ``Delta`` enclosed in
    intervals, so the identity holds for the exact matrix whatever ``L`` is."""
    AtPA, P2 = _forms(key, n)
    neg = _sym(P2 * (1.0 - alpha) - AtPA)  # -(A'PA - (1-alpha) P2)
    mid = 0.5 * (neg.lo + neg.hi)
    lam, Q = np.linalg.eigh(0.5 * (mid + mid.T))
    L = np.sqrt(np.maximum(lam, 0.0))[:, None] * Q.T
    LtL = Iv(L.T).contract(L, "ik,kj->ij", n)
    return L, (neg - LtL).mag()


def quadratic_upper(
    A: np.ndarray, P: np.ndarray, alpha: float, frame, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """(B,) upper bounds of ``q(s) = V(As) - (1-alpha) V(s)`` over the boxes ``[lo, hi]``
    (``s`` and ``A`` in the frame's coordinates where given, ``V = s'(T'PT)s``): ``-q(s) =
    |Ls|^2 + s'Delta s`` (:func:`_sqrt_form`), so ``q <= -sum_i dist(0, [Ls]_i)^2 + |s|'
    |Delta| |s|`` with ``[Ls]`` the exact linear ranges over the box (outward): the modes'
    own rates, where ``-mu V`` has the slowest one's for every direction."""
    n = lo.shape[-1]
    key = np.ascontiguousarray(A, float).tobytes() + np.ascontiguousarray(P, float).tobytes()
    if frame is not None:
        key += np.ascontiguousarray(frame.pw_rad, float).tobytes()
    L, Dm = _sqrt_form(key, n, float(alpha))
    Ls = Iv(lo, hi) @ L.T
    dist = np.maximum(np.maximum(Ls.lo, -Ls.hi), 0.0)
    sq = np.maximum(down((dist * dist).sum(-1) * (1 - 4 * (n + 2) * 2.0**-53)), 0.0)
    mag = np.maximum(np.abs(lo), np.abs(hi))
    e = up(np.einsum("bi,ij,bj->b", mag, Dm, mag) * (1 + 4 * (n * n + 2) * 2.0**-53))
    return up(e - sq)


__all__ = [
    "certified_margin",
    "certify_nsd",
    "global_part",
    "linearised_upper",
    "quadratic_upper",
    "second_order_upper",
]
