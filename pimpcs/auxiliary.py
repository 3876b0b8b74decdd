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

KINDS = ("none", "box", "hull")


@dataclass(frozen=True)
class AuxSettings:
    kind: str = "box"
    n_in: int = 20000
    n_origin: int = 10000
    origin_halfwidth: tuple[float, ...] = (0.5, 0.5, 0.1, 0.2, 0.2, 0.2)
    hull_k: int = 3

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"aux.kind={self.kind!r} is not one of {list(KINDS)}")
        if self.n_in < 0 or self.n_origin < 0:
            raise ValueError(
                f"aux.n_in and aux.n_origin must be >= 0, got {self.n_in}, {self.n_origin}"
            )
        if self.kind != "none" and self.n_in + self.n_origin == 0:
            raise ValueError(f"aux.kind={self.kind!r} needs n_in + n_origin > 0")
        if len(self.origin_halfwidth) != NX or min(self.origin_halfwidth) < 0:
            raise ValueError(f"aux.origin_halfwidth needs {NX} non-negative values")
        if self.hull_k < 2:
            raise ValueError(f"aux.hull_k must be >= 2, got {self.hull_k}")
        object.__setattr__(self, "origin_halfwidth", tuple(map(float, self.origin_halfwidth)))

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
