"""The coordinates the boxes live in: ``z = T w`` (``z = s - s*``), by default ``T = L'^{-1}``
with ``P = L L'`` (Cholesky), so ``V(z) = w'(T'PT)w`` with ``T'PT ~ I``: ``{V <= c}`` is a ball
in ``w``. Axis-aligned boxes then fit the level sets (in the plant's own coordinates a strongly
correlated ``P`` makes every box reach far inside and outside the level it sits on).

Soundness does not depend on ``T`` being exact: ``P_w = T'PT`` is enclosed as an interval
matrix, ``T`` is certified invertible (so every ``z`` is some ``T w``), and every bound is of
the exact functions of ``w`` these floats define.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pimpcs.verification.intervals import Iv, down, up
from pimpcs.verification.quadratic import v_bounds


@dataclass(frozen=True, eq=False)
class Frame:
    T: np.ndarray  # (n, n): z = T w
    pw_rad: np.ndarray  # |T'PT - I| elementwise (an upper bound)

    @property
    def n(self) -> int:
        return self.T.shape[0]


def make_frame(P: np.ndarray) -> Frame:
    L = np.linalg.cholesky(P)
    T = np.linalg.inv(L.T)
    return frame_of(T, P)


def frame_of(T: np.ndarray, P: np.ndarray) -> Frame:
    n = T.shape[0]
    PT = Iv(np.asarray(P, float)).contract(T, "ik,kj->ij", n)
    Pw = _tpt(T, PT)
    rad = (Pw - np.eye(n)).mag()
    return Frame(np.asarray(T, float), up(rad))


def _tpt(T: np.ndarray, PT: Iv) -> Iv:
    """``T' [PT]`` with the interval ``PT``: T' is exact, ``[PT]`` interval: by columns."""
    n = T.shape[0]
    # (T' X)_{ij} = sum_k T_ki X_kj: contract X's first axis with the exact T
    Xt = Iv(PT.lo.T, PT.hi.T)  # X'_{jk}
    out = Xt.contract(T, "jk,ki->ji", n)  # sum_k X_kj T_ki = (T'X)_{ij}, transposed
    return Iv(out.lo.T, out.hi.T)


def certify_invertible(T: np.ndarray) -> bool:
    """``||inv(T) T - I||_inf < 1`` in intervals: then ``T`` is invertible."""
    n = T.shape[0]
    R = np.linalg.inv(T)
    E = Iv(R).contract(T, "ik,kj->ij", n) - np.eye(n)
    return bool(E.mag().sum(1).max() < 1.0)


def v_bounds_w(lo: np.ndarray, hi: np.ndarray, fr: Frame) -> tuple[np.ndarray, np.ndarray]:
    """Sound bounds of ``V = w'(T'PT)w`` over boxes in ``w``: ``|w|^2 +- |w|'R|w|`` with
    ``R >= |T'PT - I|`` (the ``|w|^2`` part exactly by :func:`~.quadratic.v_bounds`)."""
    n = lo.shape[-1]
    vl, vh = v_bounds(lo, hi, np.eye(n))
    mag = np.maximum(np.abs(lo), np.abs(hi))
    e = up(np.einsum("bi,ij,bj->b", mag, fr.pw_rad, mag) * (1 + 4 * (n * n + 2) * 2.0**-53))
    return np.maximum(down(vl - e), 0.0), up(vh + e)


def level_halfwidth(fr: Frame, b: float) -> float:
    """An upper bound of ``max |w_i|`` over ``{w'(T'PT)w <= b}``: ``T'PT >= (1 - r) I`` with
    ``r >= ||T'PT - I||_inf`` (Gershgorin: every eigenvalue within ``r`` of 1), so ``|w_i|^2
    <= |w|^2 <= b / (1 - r)``; ``inf`` if ``r >= 1``."""
    r = float(up(fr.pw_rad.sum(1).max()))
    if not r < 1:
        return float("inf")
    return float(up(np.sqrt(up(b / down(1.0 - r))) * (1 + 4 * 2.0**-52)))


def contains_level(fr: Frame, b: float, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether the box ``[lo, hi]`` contains ``{V <= b}`` (:func:`level_halfwidth`)."""
    h = level_halfwidth(fr, b)
    return bool(np.isfinite(h) and (np.asarray(lo) <= -h).all() and (np.asarray(hi) >= h).all())


__all__ = [
    "Frame",
    "certify_invertible",
    "contains_level",
    "frame_of",
    "level_halfwidth",
    "make_frame",
    "v_bounds_w",
]
