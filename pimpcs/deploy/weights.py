"""The trained MLP's weights, activations and normalisation as float64 arrays: what every
export (C, the numpy runtime, the safety filter's compiled check) is written from."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from pimpcs.learn.model import ACTIVATIONS, MLP

# --------------------------------------------------------------------------------------------
# Weights in float64, read once from the model


@dataclass(frozen=True)
class _Activation:
    """An elementwise activation with the constants torch uses for it."""

    kind: str  # a key of pimpcs.learn.model.ACTIVATIONS
    alpha: float = 1.0  # elu
    beta: float = 1.0  # softplus
    threshold: float = 20.0  # softplus: linear above beta * x > threshold


@dataclass(frozen=True)
class _Weights:
    """The model as float64 arrays: ``u = u_mean + u_scale @ net((s - s_mean) / s_std)``."""

    s_mean: np.ndarray
    s_std: np.ndarray
    u_mean: np.ndarray
    u_scale: np.ndarray
    layers: tuple[tuple[np.ndarray, np.ndarray], ...]  # (W (out, in), b (out,))
    acts: tuple[_Activation, ...]  # one between consecutive layers

    @property
    def n_in(self) -> int:
        return self.layers[0][0].shape[1]

    @property
    def n_out(self) -> int:
        return self.layers[-1][0].shape[0]

    @property
    def max_width(self) -> int:
        return max([self.n_in] + [W.shape[0] for W, _ in self.layers])


def _activation(mod: nn.Module) -> _Activation:
    """The kind (a key of :data:`~pimpcs.learn.model.ACTIVATIONS`) and parameters of ``mod``."""
    kind = next((k for k, cls in ACTIVATIONS.items() if isinstance(mod, cls)), None)
    if kind is None:
        raise ValueError(f"cannot export activation {type(mod).__name__}")
    params = {"elu": ("alpha",), "softplus": ("beta", "threshold")}.get(kind, ())
    return _Activation(kind, **{p: float(getattr(mod, p)) for p in params})


def _f64(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(device="cpu", dtype=torch.float64).numpy().copy()


def _weights(model: MLP) -> _Weights:
    """Read the alternating ``Linear, activation, ..., Linear`` stack and the buffers."""
    mods = list(model.net)
    if not mods or len(mods) % 2 == 0:
        raise ValueError("model.net must be Linear, activation, ..., Linear")
    layers, acts = [], []
    for i, mod in enumerate(mods):
        if i % 2 == 0:
            if not isinstance(mod, nn.Linear):
                raise ValueError(f"model.net[{i}] must be nn.Linear, got {type(mod).__name__}")
            b = _f64(mod.bias) if mod.bias is not None else np.zeros(mod.out_features)
            layers.append((_f64(mod.weight), b))
        else:
            acts.append(_activation(mod))
    w = _Weights(
        s_mean=_f64(model.s_mean),
        s_std=_f64(model.s_std),
        u_mean=_f64(model.u_mean),
        u_scale=_f64(model.u_scale),
        layers=tuple(layers),
        acts=tuple(acts),
    )
    for (W, _), (W2, _) in zip(w.layers[:-1], w.layers[1:]):
        if W2.shape[1] != W.shape[0]:
            raise ValueError(f"layer widths do not chain: {W.shape} then {W2.shape}")
    shapes = {
        "s_mean": (w.s_mean.shape, (w.n_in,)),
        "s_std": (w.s_std.shape, (w.n_in,)),
        "u_mean": (w.u_mean.shape, (w.n_out,)),
        "u_scale": (w.u_scale.shape, (w.n_out, w.n_out)),
    }
    for key, (got, want) in shapes.items():
        if got != want:
            raise ValueError(f"model.{key} has shape {got}, expected {want}")
    arrays = [w.s_mean, w.s_std, w.u_mean, w.u_scale, *(a for lb in w.layers for a in lb)]
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise ValueError("model has non-finite weights or normalisation; refusing to export")
    return w
