"""A tight enclosure of the network's Jacobian over a box: the centred form
``du/ds(X) in du/ds(m) + sum_k [d2u/ds ds_k](X) (X_k - m_k)`` with the Hessian enclosed by
second-order forward-mode intervals.

Why: the direct interval Jacobian sums ``|W| |sigma'-range| |W|`` over the hidden units, where
the true variations over a small box are correlated and partly cancel (e.g. the two outputs'
difference, which a plant may amplify); the centred form has the point Jacobian exact and only
the Hessian's wrapping times the box radius. Smooth activations only (sigmoid, tanh, identity).
"""

from __future__ import annotations

import numpy as np

from pimpcs.verification.elementary import itanh, sigmoid
from pimpcs.verification.intervals import Iv, down, r_matvec, up

# where sigma'' has its extrema: sigmoid z = +-ln(2 + sqrt 3), tanh z = +-artanh(1/sqrt 3)
_CRIT = {"sigmoid": 1.3169578969248166, "tanh": 0.6584789484624083}
_SLACK = 1e-9


def _second(act: str, z: Iv) -> tuple[Iv, Iv]:
    """Enclosures of ``act'(z)`` and ``act''(z)`` over the intervals ``z``."""
    if act == "identity":
        one = np.ones_like(z.lo)
        return Iv(one), Iv(np.zeros_like(z.lo))

    def at(x: np.ndarray) -> tuple[Iv, Iv]:
        if act == "sigmoid":
            s = sigmoid(Iv(x))
            d1 = s * (1.0 - s)
            return d1, d1 * (1.0 - s * 2.0)
        t = itanh(Iv(x))
        d1 = 1.0 - t.sqr()
        return d1, t * d1 * -2.0

    a1, a2 = at(z.lo)
    b1, b2 = at(z.hi)
    # act' is unimodal (max at 0): the ends, and its top if 0 is inside
    top = 0.25 if act == "sigmoid" else 1.0
    d1_lo = np.minimum(a1.lo, b1.lo)
    d1_hi = np.where((z.lo <= 0) & (z.hi >= 0), top, np.maximum(a1.hi, b1.hi))
    # act'' is odd with one max at -c and one min at +c: the ends, and those if inside
    c = _CRIT[act]
    pk = at(np.array([-c]))[1]  # its maximum value (an enclosure of it)
    d2_lo = np.minimum(a2.lo, b2.lo)
    d2_hi = np.maximum(a2.hi, b2.hi)
    has_max = (z.lo <= -c + _SLACK) & (z.hi >= -c - _SLACK)
    has_min = (z.lo <= c + _SLACK) & (z.hi >= c - _SLACK)
    d2_hi = np.where(has_max, np.maximum(d2_hi, pk.hi[0]), d2_hi)
    d2_lo = np.where(has_min, np.minimum(d2_lo, -pk.hi[0]), d2_lo)
    return Iv(np.maximum(d1_lo, 0.0), np.minimum(d1_hi, top)), Iv(d2_lo, d2_hi)


def first_layer(net, T: np.ndarray, c: np.ndarray) -> tuple[Iv, Iv]:
    """The first affine layer as a function of whitened coordinates ``w`` (``s = c + T w``):
    ``C w + d`` with ``C = W0 diag(1/std) T`` and ``d = W0 (c - mean)/std + b0`` enclosed as
    intervals (outward; ``W0``, ``T`` exact, the division not)."""
    W0, b0 = net.layers[0]
    h, n = W0.shape
    inv = Iv(np.ones(len(net.s_std))) / net.s_std
    WD = Iv(np.asarray(W0, float)) * Iv(inv.lo[None, :], inv.hi[None, :])
    C = WD.contract(np.asarray(T, float), "ik,kj->ij", n)
    x = (Iv(np.asarray(c, float)) - net.s_mean) / net.s_std
    d = x @ np.asarray(W0, float).T + b0
    return C, d


def _matvec(M: Iv, x: Iv) -> Iv:
    """``M x`` for interval matrices (..., m, k) and vectors (..., k), outward."""
    t = Iv(M.lo, M.hi) * Iv(x.lo[..., None, :], x.hi[..., None, :])
    out = t[..., 0]
    for q in range(1, t.shape[-1]):
        out = out + t[..., q]
    return out


def _layers(
    net, lo: np.ndarray, hi: np.ndarray, second: bool, first: tuple | None = None,
    hidden: bool = False,
):  # fmt: skip
    """Value, gradient and (if ``second``) Hessian enclosures of the outputs over boxes; with
    ``first`` (:func:`first_layer`) the boxes are in whitened coordinates ``w``: the first
    layer's pre-activations over the box are then exact linear ranges of ``w`` (no bounding
    box of the correlated plant states in between). ``hidden``: those of the last hidden
    layer's outputs, before the output scaling."""
    B, n = lo.shape
    hess = Iv(np.zeros((B, n, n, n))) if second else None
    last = len(net.layers) - 1
    if first is None:
        z = (Iv(lo, hi) - net.s_mean) / net.s_std
        inv = Iv(np.ones(n)) / net.s_std  # d z / d s = diag(1/std), outward
        grad = Iv(
            np.broadcast_to(np.diag(inv.lo), (B, n, n)),
            np.broadcast_to(np.diag(inv.hi), (B, n, n)),
        )
    else:
        C, d = first
    for j, (W, b) in enumerate(net.layers):
        k = W.shape[1]
        if j == 0 and first is not None:
            z = _matvec(Iv(C.lo[None], C.hi[None]), Iv(lo, hi)) + d
            grad = Iv(
                np.broadcast_to(C.lo, (B, *C.lo.shape)), np.broadcast_to(C.hi, (B, *C.hi.shape))
            )
            if second:  # affine in w: no curvature yet
                hess = Iv(np.zeros((B, W.shape[0], n, n)))
        else:
            z = z @ W.T + b
            grad = grad.contract(W, "bkn,mk->bmn", k)
            if second:
                hess = hess.contract(W, "bknq,mk->bmnq", k)
        if j < last:
            d1, d2 = _second(net.act, z)
            if second:
                outer = Iv(grad.lo[..., :, None], grad.hi[..., :, None]) * Iv(
                    grad.lo[..., None, :], grad.hi[..., None, :]
                )
                hess = (
                    Iv(d2.lo[..., None, None], d2.hi[..., None, None]) * outer
                    + Iv(d1.lo[..., None, None], d1.hi[..., None, None]) * hess
                )
            grad = Iv(d1.lo[..., None], d1.hi[..., None]) * grad
            z = {"sigmoid": sigmoid, "tanh": itanh}.get(net.act, lambda x: x)(z)
    if hidden:
        return grad, hess
    k = net.u_scale.shape[1]
    grad = grad.contract(net.u_scale, "bkn,mk->bmn", k)
    if second:
        hess = hess.contract(net.u_scale, "bknq,mk->bmnq", k)
    return grad, hess


def tight_jacobian(net, lo: np.ndarray, hi: np.ndarray, first: tuple | None = None) -> Iv | None:
    """(B, nu, nx) an enclosure of ``du/ds`` over the boxes (centred form), or None for an
    activation that is not twice differentiable (relu). With ``first`` (:func:`first_layer`)
    the boxes are in whitened coordinates and the result is ``du/dw``."""
    if net.act not in ("sigmoid", "tanh", "identity"):
        return None
    m = 0.5 * lo + 0.5 * hi
    gm, _ = _layers(net, m, m, second=False, first=first)
    _, H = _layers(net, lo, hi, second=True, first=first)
    dev = Iv(down(lo - m), up(hi - m))  # the exact deviations, outward
    t = H * Iv(dev.lo[:, None, None, :], dev.hi[:, None, None, :])
    acc = t[..., 0]
    for q in range(1, t.shape[-1]):
        acc = acc + t[..., q]
    return gm + acc


def tight_product(net, lo: np.ndarray, hi: np.ndarray, first: tuple | None, S: Iv) -> Iv | None:
    """(B, m, nx) an enclosure of ``S(x) du/ds(x)`` over the boxes, for any ``S(x)`` in the
    interval matrices ``S`` (B, m, nu): the matrix that maps the network's output on (the
    closed loop's ``dF/du``) applied to the hidden units before their sum. With ``u =
    u_mean + u_scale h(x)`` (``h`` the last hidden layer) and ``S_m`` the float midpoint of
    ``[S u_scale]`` (computed in intervals): ``S du/ds = S_m dh/ds + (S u_scale - S_m) dh/ds``,
    the first in the centred form ``S_m dh/ds(m) + sum_q (S_m [d2h/ds ds_q]) (x_q - m_q)``
    (``S_m`` exact, so the hidden units' contributions cancel where their weights do: a
    difference of two outputs that the plant amplifies is enclosed through the difference of
    their weights, not as the sum of two widths), the second (a thin interval times the hidden
    Jacobian) in intervals. None for an activation that is not twice
    differentiable."""
    if net.act not in ("sigmoid", "tanh", "identity"):
        return None
    m = 0.5 * lo + 0.5 * hi
    gm, _ = _layers(net, m, m, second=False, first=first, hidden=True)  # (B, k, n)
    gbox, H = _layers(net, lo, hi, second=True, first=first, hidden=True)  # (B,k,n), (B,k,n,n)
    k = net.u_scale.shape[1]
    nu = net.u_scale.shape[0]
    SU = S.contract(np.asarray(net.u_scale, float), "bmj,jk->bmk", nu)  # [S u_scale]
    Sm = 0.5 * SU.lo + 0.5 * SU.hi
    R = SU - Sm  # thin
    dev = Iv(down(lo - m), up(hi - m))
    t = H * Iv(dev.lo[:, None, None, :], dev.hi[:, None, None, :])
    acc = t[..., 0]
    for q in range(1, t.shape[-1]):
        acc = acc + t[..., q]  # (B, k, n): the centred hidden Jacobian's deviation part
    cen = Iv(gm.lo, gm.hi) + acc  # dh/ds over the box, centred
    Jh = cen.intersect(Iv(gbox.lo, gbox.hi))
    main = Iv(*_contract_b(gm, Sm, k)) + Iv(*_contract_b(acc, Sm, k))
    # the same product over the direct enclosure (tighter for large boxes of steep units)
    main = main.intersect(Iv(*_contract_b(Jh, Sm, k)))
    rest = _matmul_iv(R, Jh)
    return main + rest


def _contract_b(x: Iv, M: np.ndarray, k: int):
    """``sum_k M[b, m, k] x[b, k, n]`` for interval ``x`` and exact float ``M`` (outward)."""
    return r_matvec(x.lo, x.hi, M, "bkn,bmk->bmn", k)


def _matmul_iv(R: Iv, J: Iv) -> Iv:
    """``R J`` for interval matrices (B, m, k) and (B, k, n), outward."""
    t = Iv(R.lo[..., :, :, None], R.hi[..., :, :, None]) * Iv(J.lo[:, None], J.hi[:, None])
    out = t[..., 0, :]
    for q in range(1, t.shape[-2]):
        out = out + t[..., q, :]
    return out


__all__ = ["first_layer", "tight_jacobian", "tight_product"]
