"""The surrogate ``h(s) -> u_c``: the paper's MLP (6-10-10-10-2, sigmoid, 312 parameters).

Optional standardisation of inputs and whitening of outputs lives *inside* the module as
buffers, so the exported TorchScript controller maps raw states to raw corrections.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from pimpcs.util.schema import setting, validate

ACTIVATIONS = {
    "sigmoid": nn.Sigmoid,
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "softplus": nn.Softplus,
}


@dataclass(frozen=True)
class ModelSettings:
    hidden: int = setting(10, ge=1, le=65_536)
    depth: int = setting(3, ge=1, le=64)  # hidden layers: linear layers k = depth + 1
    activation: str = setting("sigmoid", choices=tuple(ACTIVATIONS))
    normalize: bool = True

    def __post_init__(self) -> None:
        validate(self, "model")


def parameter_count(settings: ModelSettings, n_in: int, n_out: int) -> int:
    """The number of weights and biases of :class:`MLP` ``(settings, n_in, n_out)``, without
    making it (a size check before anything is allocated)."""
    widths = [n_in] + [settings.hidden] * settings.depth + [n_out]
    return sum(a * b + b for a, b in zip(widths[:-1], widths[1:]))


class MLP(nn.Module):
    """``h_k o sigma o ... o sigma o h_1`` with affine input/output standardisation."""

    def __init__(self, settings: ModelSettings, n_in: int, n_out: int) -> None:
        super().__init__()
        widths = [n_in] + [settings.hidden] * settings.depth + [n_out]
        layers: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:]):
            lin = nn.Linear(a, b)
            # Kaiming-uniform (PyTorch's default scheme, stated explicitly for reproducibility)
            nn.init.kaiming_uniform_(lin.weight, a=math.sqrt(5))
            bound = 1 / math.sqrt(a)
            nn.init.uniform_(lin.bias, -bound, bound)
            layers += [lin, ACTIVATIONS[settings.activation]()]
        self.net = nn.Sequential(*layers[:-1])
        self.register_buffer("s_mean", torch.zeros(n_in))
        self.register_buffer("s_std", torch.ones(n_in))
        self.register_buffer("u_mean", torch.zeros(n_out))
        self.register_buffer("u_scale", torch.eye(n_out))

    def set_normalization(self, s: np.ndarray, u: np.ndarray) -> None:
        def t(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(a, dtype=self.s_mean.dtype)

        self.s_mean.copy_(t(s.mean(0)))
        self.s_std.copy_(t(np.maximum(s.std(0), 1e-6)))
        self.u_mean.copy_(t(u.mean(0)))
        # Whitening of the controls: u = u_mean + C^(1/2) z. Inputs of a plant are often strongly
        # correlated (e.g. a common mode and a small differential); per-input scaling leaves
        # the differential mode, to which L2 is ~500x more sensitive through L/J, badly
        # conditioned and the MLP then learns the common mode extremely slowly.
        w, Q = np.linalg.eigh(np.cov(u.T).reshape(u.shape[1], u.shape[1]))
        self.u_scale.copy_(t(Q * np.sqrt(np.maximum(w, 1e-12))))

    __jit_unused_properties__ = ["linears"]  # Python-side only: not part of the export

    @property
    def linears(self) -> list[nn.Linear]:
        """The affine layers ``h_1 .. h_k`` of ``net``, in order."""
        return [m for m in self.net if isinstance(m, nn.Linear)]

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        z = (s - self.s_mean) / self.s_std
        return self.net(z) @ self.u_scale.T + self.u_mean


class StackedMLP(nn.Module):
    """``M`` :class:`MLP` of one architecture as stacked weights, for training them as one.

    ``forward`` maps member ``i``'s rows ``x[i]`` (M, R, n_in) through member ``i``'s network
    with one batched matrix product per layer. The activations are kept feature-major
    (M, width, R), so each product is ``W (out, in) @ Z (in, R)`` with the long row axis as
    the matrices' wide side, 1.3-1.5x faster than ``Z (R, in) @ W.T`` for the paper's 10-wide
    layers; with no ``torch.func.vmap`` dispatch per operation, training the 3 seeds of a
    tuning trial is 1.4x and 25 members 1.15x faster than vmap of the modules
    (``benchmarks/bench_ensemble.py``, the paper's MLP). Gradients of member ``i``'s
    loss reach only its weights.
    """

    def __init__(self, models: Sequence[MLP]) -> None:
        super().__init__()
        lins = [model.linears for model in models]
        k = len(lins[0])
        # nn.Linear's (out, in) weights and (out, 1) biases, stacked over the members
        self.weights = nn.ParameterList(
            torch.stack([layer[j].weight.detach() for layer in lins]).contiguous() for j in range(k)
        )
        self.biases = nn.ParameterList(
            torch.stack([layer[j].bias.detach() for layer in lins])[:, :, None].contiguous()
            for j in range(k)
        )
        # the activation (depth >= 1: there is one); stateless, so a copy of member 0's
        self.act = copy.deepcopy(next(m for m in models[0].net if not isinstance(m, nn.Linear)))
        self.register_buffer("s_mean", torch.stack([m.s_mean for m in models])[:, None])
        self.register_buffer("s_std", torch.stack([m.s_std for m in models])[:, None])
        self.register_buffer("u_mean", torch.stack([m.u_mean for m in models])[:, :, None])
        self.register_buffer("u_scale", torch.stack([m.u_scale for m in models]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = ((x - self.s_mean) / self.s_std).transpose(1, 2)  # (M, n_in, R)
        last = len(self.weights) - 1
        for j, (W, b) in enumerate(zip(self.weights, self.biases)):
            z = torch.baddbmm(b, W, z)
            if j < last:
                z = self.act(z)
        return torch.baddbmm(self.u_mean, self.u_scale, z).transpose(1, 2)  # (M, R, n_out)

    @torch.no_grad()
    def unstack(self, models: Sequence[MLP]) -> None:
        """Copy member ``i``'s trained weights into ``models[i]``."""
        for i, model in enumerate(models):
            for lin, W, b in zip(model.linears, self.weights, self.biases):
                lin.weight.copy_(W[i])
                lin.bias.copy_(b[i, :, 0])


def n_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def export_torchscript(model: MLP, path: str) -> None:
    """Save ``model`` as TorchScript mapping float32 states (N, 6) to ``u_c`` (N, 2).

    The exported module is a float32 copy; it equals the in-process model exactly when that
    was trained in float32 (the default), up to rounding otherwise.
    """
    m = copy.deepcopy(model).float().eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchScript is deprecated in torch 2.13 but works
        torch.jit.save(torch.jit.script(m), path)
