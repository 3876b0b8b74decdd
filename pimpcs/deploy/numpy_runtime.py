"""The controller as a pure numpy forward: a third independent runtime beside TorchScript and
ONNX, used to cross-check the other exports and to run the controller where only numpy is."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pimpcs.deploy.weights import _Activation, _weights
from pimpcs.learn.model import MLP


def _np_act(a: _Activation, x: np.ndarray) -> np.ndarray:
    """Elementwise activation, branch for branch as torch computes it on the CPU."""
    if a.kind == "sigmoid":
        e = np.exp(-np.abs(x))  # stable: never exp of a large positive number
        return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    if a.kind == "tanh":
        return np.tanh(x)
    if a.kind == "relu":
        return np.where(x < 0, 0.0, x)  # NaN propagates, as in torch
    if a.kind == "elu":
        return np.where(x > 0, x, a.alpha * np.expm1(np.minimum(x, 0.0)))
    if a.kind == "softplus":
        bx = x * a.beta
        return np.where(bx > a.threshold, x, np.log1p(np.exp(np.minimum(bx, a.threshold))) / a.beta)
    raise ValueError(f"unknown activation {a.kind!r}")


def numpy_forward(model: MLP) -> Callable[[np.ndarray], np.ndarray]:
    """A float64 numpy copy of ``model``: (B, n_in) -> (B, n_out), or (n_in,) -> (n_out,).

    An independent third implementation of the forward pass (no torch at call time), used to
    cross-check the TorchScript, ONNX and C exports and to run the controller where only numpy is
    available. The weights are copied now; later changes to ``model`` do not affect it.
    """
    w = _weights(model)

    def forward(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        one = s.ndim == 1
        z = np.atleast_2d(s)
        if z.shape[1] != w.n_in:
            raise ValueError(f"states must have {w.n_in} columns, got shape {s.shape}")
        z = (z - w.s_mean) / w.s_std
        for i, (W, b) in enumerate(w.layers):
            z = z @ W.T + b
            if i < len(w.acts):
                z = _np_act(w.acts[i], z)
        u = z @ w.u_scale.T + w.u_mean
        return u[0] if one else u

    return forward


__all__ = ["numpy_forward"]
