"""What every peer shares: its policy on pimpcs's control law, the controller folder, the box of
states it samples, and the numbers the comparison reports.

A peer's policy maps the raw state ``s`` to the *total* input ``u`` (do-mpc's MPC and
NeuroMANCER's policy both command the plant's input, within its limits). pimpcs's controller
folders hold a correction ``u_c`` applied as ``u = sat(u_e + K s + u_c)``, so
:class:`OnControlLaw` exports ``u_c = u_peer(s) - u_e - K s``: the plant then applies
``sat(u_peer(s)) = u_peer(s)`` (the peers' outputs are within the limits), exactly the
peer's command. :func:`export_folder` checks that, on states drawn from the box, against the
peer's own forward (``max_abs_err``).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from pimpcs.systems.base import System


class OnControlLaw(nn.Module):
    """``u_c = policy(s) - u_e - K s``: a total-input policy as pimpcs's correction (float32)."""

    def __init__(self, policy: nn.Module, system: System) -> None:
        super().__init__()
        self.policy = policy
        self.register_buffer("u_e", torch.as_tensor(system.u_e, dtype=torch.float32))
        self.register_buffer("K_T", torch.as_tensor(system.K.T.copy(), dtype=torch.float32))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.policy(s) - self.u_e - s @ self.K_T


class ScaledClipped(nn.Module):
    """``clip(y_shift + y_range * net((s - x_shift) / x_range), lo, hi)``: a network trained on
    box-scaled states and inputs (do-mpc's scaling), clipped to the input limits."""

    def __init__(self, net: nn.Module, x_shift, x_range, y_shift, y_range, lo, hi) -> None:
        super().__init__()
        self.net = net
        arrays = dict(x_shift=x_shift, x_range=x_range, y_shift=y_shift, y_range=y_range)
        for k, v in (arrays | {"lo": lo, "hi": hi}).items():
            a = np.asarray(v, float).ravel()
            self.register_buffer(k, torch.as_tensor(a, dtype=torch.float32))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        y = self.net((s - self.x_shift) / self.x_range) * self.y_range + self.y_shift
        return torch.minimum(torch.maximum(y, self.lo), self.hi)


def state_box(
    system: System, low: tuple[float, ...] | None, high: tuple[float, ...] | None
) -> tuple[np.ndarray, np.ndarray]:
    """The box of states the peers sample (``peers.box_low`` / ``peers.box_high``; null: the
    smallest box holding the system's start and OOD boxes, its goal box where that is finite
    and the origin, within its state constraints: from where it starts to where it lands).

    do-mpc needs finite bounds on every state to sample and to scale; the DPC draws its
    training starts from the same box."""
    lo_s, hi_s = (np.asarray(b, float) for b in system.start_box)
    lo_o, hi_o = (np.asarray(b, float) for b in system.ood_box)
    g_lo, g_hi = np.asarray(system.goal_lower, float), np.asarray(system.goal_upper, float)
    lo = np.minimum.reduce(
        [lo_s, lo_o, np.where(np.isfinite(g_lo), g_lo, 0.0), np.zeros(system.nx)]
    )
    hi = np.maximum.reduce(
        [hi_s, hi_o, np.where(np.isfinite(g_hi), g_hi, 0.0), np.zeros(system.nx)]
    )
    lo = lo if low is None else np.asarray(low, float)
    hi = hi if high is None else np.asarray(high, float)
    lo = np.maximum(lo, system.state_lower)  # -inf where free
    hi = np.minimum(hi, system.state_upper)
    return lo, hi


def n_parameters(m: nn.Module) -> int:
    return int(sum(t.numel() for t in m.parameters()))


def export_folder(
    policy: nn.Module,
    system: System,
    out_dir: Path,
    probe: np.ndarray,
    own: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict[str, float]:
    """Write ``out_dir/controller.pt`` (traced TorchScript of :class:`OnControlLaw`) and
    ``system.json``; return ``max_abs_err``, the largest difference on ``probe`` between the
    plant's input from the folder (``u_e + K s + u_c``) and the peer's own command ``own(s)``
    (its API's forward; the policy itself where None)."""
    law = OnControlLaw(policy, system).eval()
    s32 = torch.as_tensor(probe, dtype=torch.float32)
    out_dir.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # TorchScript is deprecated in torch 2.13 but works
        traced = torch.jit.trace(law, s32[:4], check_inputs=[(s32[:1],), (s32,)])
        torch.jit.save(traced, str(out_dir / "controller.pt"))
    system.write_system_json(out_dir / "system.json")
    loaded = torch.jit.load(str(out_dir / "controller.pt")).eval()
    with torch.no_grad():
        u_c = loaded(s32).double().numpy()
        mine = policy(s32).double().numpy() if own is None else None
    u = system.u_e + probe @ system.K.T + u_c
    ref = own(probe) if own is not None else mine
    return {"max_abs_err": float(np.abs(u - ref).max())}


def torchscript_us(module: Any, states: np.ndarray, n: int = 500) -> float:
    """Median microseconds of one-state calls of a loaded TorchScript controller (as
    ``latency/torchscript_us`` of pimpcs's runs: float32 input, inference mode)."""
    s = torch.as_tensor(np.atleast_2d(states), dtype=torch.float32)
    t = np.empty(n)
    with torch.inference_mode():
        for i in range(20):
            module(s[i % len(s) : i % len(s) + 1])
        for i in range(n):
            x = s[i % len(s) : i % len(s) + 1]
            t0 = time.perf_counter()
            module(x)
            t[i] = time.perf_counter() - t0
    return float(np.median(t) * 1e6)


@dataclass
class Trained:
    """What a peer's adapter returns: its policy (raw state -> total input, a torch module),
    the peer's own forward for the export check, what it cost and what it logged."""

    policy: nn.Module
    own: Callable[[np.ndarray], np.ndarray] | None
    summary: dict[str, float]  # train/wall_s, peer/expert_solves, model/n_parameters, ...
    history: list[dict[str, float]] = field(default_factory=list)  # per epoch
    settings: dict[str, Any] = field(default_factory=dict)  # what the peer was given
