"""Auxiliary states ``S~`` for the augmented losses L3~ and L4~ (state-only terms).

``box``: uniform in the axis-aligned bounding box of the states of D, a documented superset of
the paper's convex hull H (uniform sampling of a 6-D hull of 82k points is impractical).
``hull``: random convex combinations of ``hull_k`` states of D (Dirichlet(1) weights): always
inside H, denser where D is dense. Both add ``n_origin`` uniform samples in the box H0 around the
origin (``|s_i| <= origin_halfwidth_i``, ``y >= 0``: feasible states near the landing point).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pimpcs.systems.base import System, check_length
from pimpcs.util.schema import setting, validate

KINDS = ("none", "box", "hull")


@dataclass(frozen=True)
class AuxSettings:
    kind: str = setting("box", choices=KINDS)
    n_in: int = setting(20000, ge=0)
    n_origin: int = setting(10000, ge=0)
    # half-widths of the box around the origin; null: the system's aux_halfwidth
    origin_halfwidth: tuple[float, ...] | None = setting(None, ge=0)
    hull_k: int = setting(3, ge=2)

    def __post_init__(self) -> None:
        validate(self, "aux")
        if self.kind != "none" and self.n_in + self.n_origin == 0:
            raise ValueError(f"aux.kind={self.kind!r} needs aux.n_in + aux.n_origin > 0")

    def for_system(self, system: System) -> AuxSettings:
        """Raise a ``ValueError`` naming the key if ``origin_halfwidth`` does not fit ``system``."""
        check_length(
            "aux.origin_halfwidth",
            self.origin_halfwidth,
            system.nx,
            f"one per state of {system.name}",
        )
        return self

    @property
    def enabled(self) -> bool:
        return self.kind != "none"


def sample_aux(states: np.ndarray, settings: AuxSettings, seed: int, system: System) -> np.ndarray:
    """Draw the auxiliary set from the states of D; empty (0, nx) for ``kind='none'``.

    The samples near the origin are reflected into the system's constraint box (states the
    plant may visit; a lower bound 0 maps ``y -> |y|``).
    """
    nx = system.nx
    if not settings.enabled:
        return np.empty((0, nx))
    rng = np.random.default_rng(seed)
    if settings.kind == "box":
        lo, hi = states.min(0), states.max(0)
        inner = rng.uniform(lo, hi, size=(settings.n_in, nx))
    else:
        idx = rng.integers(0, len(states), size=(settings.n_in, settings.hull_k))
        w = rng.dirichlet(np.ones(settings.hull_k), size=settings.n_in)
        inner = np.einsum("nk,nkd->nd", w, states[idx])
    hw = np.array(
        settings.origin_halfwidth if settings.origin_halfwidth is not None else system.aux_halfwidth
    )
    check_length("aux.origin_halfwidth", hw, nx, f"one per state of {system.name}")
    near = rng.uniform(-hw, hw, size=(settings.n_origin, nx))
    for i in range(nx):
        lo_i, hi_i = system.state_lower[i], system.state_upper[i]
        if np.isfinite(lo_i):
            near[:, i] = lo_i + np.abs(near[:, i] - lo_i)
        if np.isfinite(hi_i):
            near[:, i] = hi_i - np.abs(hi_i - near[:, i])
    return np.concatenate([inner, near])
