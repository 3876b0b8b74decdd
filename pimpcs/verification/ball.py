"""The ball proof: the decrease on a whole ball around the centre from one bound of the
linearisation's remainder, without branching.

Write ``G(z) = F(s* + z) - s*`` (the closed loop centred at its fixed point ``s*``),
``A = dG/dz(0)`` (float), ``||x||_P = sqrt(x'Px)`` (a norm: ``P`` is positive definite) and
``delta`` the float32 perturbation of the network's output, ``|delta| <= u_tol``. Along the
segment from ``(0, 0)`` to ``(z, delta)`` (the mean-value theorem in integral form; ``G`` is
absolutely continuous along it, the clip included):

``G(z, delta) = G(0) + A z + int_0^1 (dG/dz(t.) - A) dt z + int_0^1 dG/ddelta(t.) dt delta``

so for every ``z`` whose segment stays in a set ``S``:

``||G(z)||_P <= e + (a + L) ||z||_P``,

- ``a >= ||A||_P``: ``a = sqrt(1 - alpha - mu)``, ``mu`` the certified margin
  (:func:`.taylor.certified_margin`: ``V(A z) <= (1 - alpha - mu) V(z)`` for every ``z``);
- ``e >= ||G(0)||_P + sup ||dG/ddelta delta||_P``: ``G(0)`` enclosed at the exact centre
  (the float fixed point is a fixed point only to rounding), the second term over ``S``;
- ``L`` bounds the remainder's mean along the segment: per sub-box of ``S`` a bound ``L_j >=
  ||dG/dz - A||_P`` (the induced norm) from the derivative enclosure ``D = [dG/dw] - A T`` in
  whitened coordinates ``z = T w``: ``||(dG/dz - A) z||_P^2 = w'D'PDw <= lambda_max([D'PD])
  |w|^2`` and ``|w|^2 <= V(z) / (1 - r)`` (``r >= ||T'PT - I||``), ``lambda_max`` bounded by
  Gershgorin on the interval matrix; then ``L`` = the radial mean of the largest ``L_j`` met
  at each radius (:func:`radial_mean`: the norm of an average is at most the average norm,
  and the segment meets the inner sub-boxes first).

With ``beta = sqrt(1 - alpha)``: if ``a + L < beta``, every ``z`` of ``S`` with ``||z||_P >=
rho_in = e / (beta - a - L)`` has ``||G(z)||_P <= beta ||z||_P``, i.e. ``V(F(s)) <= (1 -
alpha) V(s)``, and every ``z`` with ``||z||_P <= rho_in`` maps into ``||G||_P <= beta rho_in``.
``S`` is the ball ``|w| <= R`` (segments from the centre stay in it), covered by the sub-boxes
of the cube ``[-R, R]^n`` (``k`` per axis) that meet it; ``{V <= (1 - r) R^2}`` lies in it.
Hence, with ``c = (1 - r) R^2`` and ``c_in = rho_in^2``: the decrease on ``c_in <= V <= c``
and ``{V <= c_in}`` maps into itself. Every quantity is an outward-rounded interval
(:mod:`.intervals`) or rounded up / down where it is a scalar bound.

The remainder ``L`` grows with ``R`` (the loop's curvature times ``R``), so the largest ``R``
with ``a + L < beta`` and ``rho_in^2 < c`` is found by bisection in ``log R``; each trial is
one vectorised batch of interval Jacobians (seconds), where branch and bound over a thin shell
around the centre needs ``~(R / r_box)^(n-1)`` boxes.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from pimpcs.verification.enclosure import ClosedLoop
from pimpcs.verification.frame import Frame, certify_invertible
from pimpcs.verification.intervals import Iv, down, up
from pimpcs.verification.quadratic import _sum_last, quad
from pimpcs.verification.taylor import certified_margin

EPS = 2.0**-52


@dataclass(frozen=True)
class BallBound:
    """The bounds of one ball ``|w| <= R`` tiled by ``k`` sub-boxes per axis."""

    R: float
    k: int
    a: float
    e: float
    L: float
    r: float  # ||T'PT - I|| bound
    boxes: int

    @property
    def level(self) -> float:
        return float(down((1.0 - self.r) * self.R * self.R))

    def rho_in(self, alpha: float) -> float:
        beta = float(down(np.sqrt(down(1.0 - alpha)) * (1 - EPS)))
        gap = float(down(down(beta - self.a) - self.L))
        return float(up(self.e / gap)) if gap > 0 else np.inf

    def inner_level(self, alpha: float) -> float:
        rho = self.rho_in(alpha)
        return float(up(rho * rho)) if np.isfinite(rho) else np.inf

    def holds(self, alpha: float) -> bool:
        ci = self.inner_level(alpha)
        return bool(np.isfinite(ci) and ci < self.level)


@dataclass
class BallProof:
    ok: bool
    level: float
    inner_level: float
    bound: BallBound | None
    tried: list[dict]
    wall_s: float
    reason: str = ""

    @property
    def boxes(self) -> int:
        return int(sum(t["boxes"] for t in self.tried))


def sub_boxes(R: float, k: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The sub-boxes of ``[-R, R]^n`` (``k`` per axis, exact float edges) that meet the ball
    ``|w| <= R``: a box whose nearest point is farther than ``R`` is left out (its distance
    rounded down, so a box that might meet the ball stays)."""
    edges = np.linspace(-R, R, k + 1)
    edges[0], edges[-1] = -R, R
    idx = np.array(list(itertools.product(range(k), repeat=n)), dtype=np.int64)
    lo, hi = edges[idx], edges[idx + 1]
    keep = nearest(lo, hi) <= R
    return lo[keep], hi[keep]


def _lambda_max_bound(D: Iv, P: np.ndarray) -> np.ndarray:
    """(B,) upper bounds of ``lambda_max(D'PD)`` over the interval matrices ``D`` (B, n, n):
    ``D'P`` with the exact ``P``, the product with ``D`` in intervals, Gershgorin on the
    magnitude (``lambda_max(S) <= ||S||_inf`` for any matrix in the enclosure)."""
    B, n, _ = D.lo.shape
    Dt = Iv(np.swapaxes(D.lo, 1, 2), np.swapaxes(D.hi, 1, 2))
    X = Dt.contract(P, "bik,kj->bij", n)  # D'P, (B, n, n)
    # S_ij = sum_k X_ik D_kj: the products (B, i, j, k), then the sum over k
    Xe = Iv(X.lo[:, :, None, :], X.hi[:, :, None, :])
    De = Iv(np.swapaxes(D.lo, 1, 2)[:, None, :, :], np.swapaxes(D.hi, 1, 2)[:, None, :, :])
    S = _sum_last(Xe * De)
    return up(S.mag().sum(-1).max(-1) * (1 + 4 * n * EPS))


def ball_bound(
    cl: ClosedLoop, P: np.ndarray, alpha: float, frame: Frame, R: float, k: int,
    batch: int = 4096,
) -> BallBound:  # fmt: skip
    """:class:`BallBound` of the ball ``|w| <= R`` (whitened coordinates of ``frame``)."""
    n, nu = cl.nx, cl.nu
    T = frame.T
    A = cl.A_center()
    a_mu = certified_margin(A @ T, P, alpha, frame)
    r = float(up(frame.pw_rad.sum(1).max()))
    if a_mu < 0 or not certify_invertible(T) or r >= 1:
        return BallBound(R, k, np.inf, np.inf, np.inf, r, 0)
    a = float(up(np.sqrt(up(1.0 - alpha - a_mu)) * (1 + EPS)))
    tol = cl.tol
    # G(0): the centre as an exact point
    z0 = np.zeros((1, n))
    G0 = cl.map(Iv(z0, z0, np.eye(n)[None], np.eye(n)[None]), None)
    e0 = float(quad(Iv(G0.lo, G0.hi), P).hi[0])
    lo_all, hi_all = sub_boxes(R, k, n)
    eye = np.eye(n + nu)
    lams, hull_lo, hull_hi = [], np.full(n, np.inf), np.full(n, -np.inf)
    for i in range(0, len(lo_all), batch):
        lo, hi = lo_all[i : i + batch], hi_all[i : i + batch]
        B = len(lo)
        d1 = np.broadcast_to(eye[:n], (B, n, n + nu))
        Z = Iv(lo, hi, d1, d1) @ T.T
        d0 = np.broadcast_to(eye[n:], (B, nu, n + nu))
        Dl = Iv(np.broadcast_to(-tol, (B, nu)), np.broadcast_to(tol, (B, nu)), d0, d0)
        F = cl.map(Z, Dl, tight=True, frame=T, wbox=(lo, hi))
        D = Iv(F.dl[..., :n], F.dh[..., :n]) - (A @ T)[None]
        lams.append(_lambda_max_bound(D, P))
        # the perturbation's effect: [dG/ddelta] delta, its hull over the sub-boxes
        if tol.any():
            Jd = Iv(F.dl[..., n:], F.dh[..., n:])
            dl = Iv(np.broadcast_to(-tol, (B, 1, nu)), np.broadcast_to(tol, (B, 1, nu)))
            dv = _sum_last(Jd * dl)
            hull_lo = np.minimum(hull_lo, dv.lo.min(0))
            hull_hi = np.maximum(hull_hi, dv.hi.max(0))
    lam = np.concatenate(lams)
    Lj = up(np.sqrt(up(lam / down(1.0 - r))) * (1 + EPS))  # per sub-box
    L = radial_mean(Lj, nearest(lo_all, hi_all), R) if np.isfinite(Lj).all() else np.inf
    ed = 0.0
    if tol.any():
        ed = float(quad(Iv(hull_lo[None], hull_hi[None]), P).hi[0])
    e = float(up((np.sqrt(up(e0)) + np.sqrt(up(ed))) * (1 + 2 * EPS)))
    return BallBound(R, k, a, e, float(L), r, len(lo_all))


def nearest(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(B,) lower bounds of ``min |w|`` over the boxes (rounded down)."""
    n = lo.shape[-1]
    near = np.where(lo > 0, lo, np.where(hi < 0, -hi, 0.0))
    return np.sqrt(np.maximum(down((near * near).sum(1) * (1 - 4 * n * EPS)), 0.0)) * (1 - EPS)


def radial_mean(Lj: np.ndarray, near: np.ndarray, R: float) -> float:
    """An upper bound of ``(1/R) int_0^R l(r) dr`` with ``l(r)`` the largest ``Lj`` of the
    sub-boxes whose nearest point is within ``r`` (every point at radius ``r`` lies in such a
    sub-box, so ``l(r)`` bounds the remainder's derivative there; ``l`` is non-decreasing,
    hence so is its mean over ``[0, rho]``, and the mean over ``[0, R]`` bounds it for every
    ``rho <= R``). Along the segment from the centre to a point at radius ``rho`` the
    remainder is then at most ``(1/rho) int_0^rho l(r) dr`` times ``||z||_P``."""
    order = np.argsort(near, kind="stable")
    r0 = np.minimum(near[order], R)
    env = np.maximum.accumulate(Lj[order])
    ends = np.append(r0[1:], R)
    widths = np.maximum(up(ends - r0), 0.0)
    total = float(up(up(env * widths).sum() * (1 + len(env) * EPS)))
    return float(up(total / R))


def prove_ball(
    cl: ClosedLoop, P: np.ndarray, alpha: float, frame: Frame, *, c_max: float,
    k: int = 3, steps: int = 24, time_limit: float = 120.0, scan: int = 16,
) -> BallProof:  # fmt: skip
    """The largest ball it proves: bisection of ``log R`` between ``R = sqrt(c_max) 1e-4`` and
    ``sqrt(c_max)`` (the ball's level ``c <= c_max``); where neither end holds, a scan of
    ``scan`` radii in between (log spaced, from the top) finds one that does first."""
    t0 = time.perf_counter()
    tried: list[dict] = []
    hi_R = float(np.sqrt(c_max / (1.0 - float(frame.pw_rad.sum(1).max()))))
    lo_R = hi_R * 1e-4
    best: BallBound | None = None

    def attempt(R: float) -> bool:
        nonlocal best
        b = ball_bound(cl, P, alpha, frame, R, k)
        ok = b.holds(alpha)
        tried.append({"R": R, "level": b.level, "inner_level": b.inner_level(alpha),
                      "a": b.a, "e": b.e, "L": b.L, "ok": ok, "boxes": b.boxes})  # fmt: skip
        if ok and (best is None or b.level > best.level):
            best = b
        return ok

    ok_lo = False
    if attempt(hi_R):
        lo_R = hi_R
    elif attempt(lo_R):
        ok_lo = True
    else:
        # with a perturbation (float32) the provable radii are a window [R1, R2] that need not
        # reach down to lo_R (rho_in ~ e / slack exceeds a small ball): a coarse scan in log R
        # from the top, then the bisection above the largest radius that holds
        grid = np.geomspace(hi_R, lo_R, scan + 2)[1:-1]
        for i, R in enumerate(grid):
            if time.perf_counter() - t0 > time_limit:
                break
            if attempt(float(R)):
                lo_R, hi_R, ok_lo = float(R), float(grid[i - 1]) if i else hi_R, True
                break
    if ok_lo:
        for _ in range(steps):
            if time.perf_counter() - t0 > time_limit:
                break
            mid = float(np.sqrt(lo_R * hi_R))
            if attempt(mid):
                lo_R = mid
            else:
                hi_R = mid
            if hi_R / lo_R < 1.02:
                break
    wall = time.perf_counter() - t0
    if best is None:
        why = "no ball: a + L >= beta or rho_in too large"
        return BallProof(False, 0.0, 0.0, None, tried, wall, why)
    return BallProof(True, best.level, best.inner_level(alpha), best, tried, wall)


__all__ = ["BallBound", "BallProof", "ball_bound", "prove_ball", "sub_boxes"]
