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

from pimpcs.dynamics import NX
from pimpcs.schema import setting, validate

KINDS = ("none", "box", "hull")


@dataclass(frozen=True)
class AuxSettings:
    kind: str = setting("box", choices=KINDS)
    n_in: int = setting(20000, ge=0)
    n_origin: int = setting(10000, ge=0)
    origin_halfwidth: tuple[float, ...] = setting((0.5, 0.5, 0.1, 0.2, 0.2, 0.2), ge=0, length=NX)
    hull_k: int = setting(3, ge=2)

    def __post_init__(self) -> None:
        validate(self, "aux")
        if self.kind != "none" and self.n_in + self.n_origin == 0:
            raise ValueError(f"aux.kind={self.kind!r} needs aux.n_in + aux.n_origin > 0")

    @property
    def enabled(self) -> bool:
        return self.kind != "none"


def sample_aux(states: np.ndarray, st: AuxSettings, seed: int) -> np.ndarray:
    """Draw the auxiliary set from the states of D; empty (0, 6) for ``kind='none'``."""
    if not st.enabled:
        return np.empty((0, NX))
    rng = np.random.default_rng(seed)
    if st.kind == "box":
        lo, hi = states.min(0), states.max(0)
        inner = rng.uniform(lo, hi, size=(st.n_in, NX))
    else:
        idx = rng.integers(0, len(states), size=(st.n_in, st.hull_k))
        w = rng.dirichlet(np.ones(st.hull_k), size=st.n_in)
        inner = np.einsum("nk,nkd->nd", w, states[idx])
    hw = np.array(st.origin_halfwidth)
    near = rng.uniform(-hw, hw, size=(st.n_origin, NX))
    near[:, 1] = np.abs(near[:, 1])
    return np.concatenate([inner, near])
