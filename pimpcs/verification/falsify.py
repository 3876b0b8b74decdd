"""Counterexamples before proofs: sampled and gradient search for states where ``V`` does not
decrease, ``V(F(s)) > (1 - alpha) V(s)``.

States are parametrised by a level ``V(s) = l`` and a direction, so the search covers every
scale of the ellipsoids at once; the worst state is refined by gradient ascent (torch float64
autograd through the same ``F``) on the scale-free ratio ``V(F(s)) / V(s)``, kept on its level.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pimpcs.verification.enclosure import ClosedLoop, quad


def on_level(P: np.ndarray, levels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random states with ``V(s) = levels[i]`` (directions uniform on the sphere, rescaled)."""
    d = rng.standard_normal((len(levels), P.shape[0]))
    return d * np.sqrt(levels / quad(d, P))[:, None]


def in_set(
    P: np.ndarray, c: float, n: int, rng: np.random.Generator, c_in: float = 0.0
) -> np.ndarray:
    """``n`` states uniform in the ellipsoid ``{V <= c}`` (volume measure), keeping only those
    with ``V >= c_in`` is the caller's job."""
    nx = P.shape[0]
    d = rng.standard_normal((n, nx))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.random(n) ** (1.0 / nx)
    L = np.linalg.cholesky(np.linalg.inv(P))  # s = sqrt(c) L z, |z| <= 1  =>  s'Ps <= c
    return np.sqrt(c) * (d * r[:, None]) @ L.T


def ratio(cl: ClosedLoop, P: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``V(F(s)) / V(s)`` (numpy)."""
    return quad(cl.map(s), P) / quad(s, P)


@dataclass
class Counterexample:
    state: np.ndarray  # in z = s - s* (the centre of V); add ``center`` for the plant's state
    v: float
    v_next: float
    ratio: float
    violates: bool
    trajectory: np.ndarray  # (T + 1, nx) from the state under F
    v_trajectory: np.ndarray

    def as_dict(self) -> dict:
        return {
            "state": self.state.tolist(),
            "V": self.v,
            "V_next": self.v_next,
            "ratio": self.ratio,
            "violates": self.violates,
            "trajectory": self.trajectory.tolist(),
            "V_trajectory": self.v_trajectory.tolist(),
        }


def scan_levels(
    cl: ClosedLoop, P: np.ndarray, levels: np.ndarray, n_dir: int = 512, seed: int = 0
) -> np.ndarray:
    """The largest sampled ``V(F)/V`` on each level (``n_dir`` random directions each)."""
    rng = np.random.default_rng(seed)
    lv = np.repeat(levels, n_dir)
    s = on_level(P, lv, rng)
    return ratio(cl, P, s).reshape(len(levels), n_dir).max(1)


def refine(
    cl: ClosedLoop, P: np.ndarray, s0: np.ndarray, steps: int = 60, lr: float = 0.05
) -> np.ndarray:
    """Gradient ascent of ``V(F(s))/V(s)`` from the rows of ``s0``, each kept on its level
    (rescaled to ``V(s0)`` after every step); returns the final states."""
    # torch is imported where used: importing this module does not load it (docs/development.md,
    # Imports)
    import torch

    Pt = torch.as_tensor(P, dtype=torch.float64)
    s = torch.as_tensor(s0, dtype=torch.float64).clone().requires_grad_(True)
    lv = quad(torch.as_tensor(s0, dtype=torch.float64), P)
    scale = torch.sqrt(lv)[:, None]
    best = s.detach().clone()
    best_r = torch.full((len(s0),), -np.inf, dtype=torch.float64)
    for _ in range(steps):
        v = ((s @ Pt) * s).sum(-1)
        f = cl.map(s)
        r = ((f @ Pt) * f).sum(-1) / v
        with torch.no_grad():
            better = r > best_r
            best[better], best_r[better] = s[better], r[better]
        (g,) = torch.autograd.grad(r.sum(), s)
        with torch.no_grad():
            step = g / (g.norm(dim=1, keepdim=True) + 1e-300) * scale * lr
            x = s + step
            x *= torch.sqrt(lv / ((x @ Pt) * x).sum(-1))[:, None]
        s = x.requires_grad_(True)
    return best.numpy()


def falsify(
    cl: ClosedLoop,
    P: np.ndarray,
    alpha: float,
    c_lo: float,
    c_hi: float,
    n: int = 20000,
    n_refine: int = 64,
    steps: int = 60,
    horizon: int = 100,
    seed: int = 0,
) -> Counterexample:
    """The worst state found in ``c_lo <= V <= c_hi``: ``n`` random states (levels log-uniform),
    then gradient ascent from the ``n_refine`` worst; with its simulated trajectory."""
    rng = np.random.default_rng(seed)
    lv = np.exp(rng.uniform(np.log(c_lo), np.log(c_hi), n))
    s = on_level(P, lv, rng)
    r = ratio(cl, P, s)
    top = np.argsort(-r)[:n_refine]
    s_ref = refine(cl, P, s[top], steps=steps)
    cand = np.concatenate([s[top], s_ref])
    rc = ratio(cl, P, cand)
    i = int(np.argmax(rc))
    return _report(cl, P, alpha, cand[i], horizon)


def _report(
    cl: ClosedLoop, P: np.ndarray, alpha: float, s: np.ndarray, horizon: int
) -> Counterexample:
    traj = [np.asarray(s, float)]
    x = traj[0][None]
    for _ in range(horizon):
        x = cl.map(x)
        traj.append(x[0])
    tr = np.array(traj)
    vt = quad(tr, P)
    return Counterexample(
        state=tr[0],
        v=float(vt[0]),
        v_next=float(vt[1]),
        ratio=float(vt[1] / vt[0]),
        violates=bool(vt[1] > (1 - alpha) * vt[0]),
        trajectory=tr,
        v_trajectory=vt,
    )


def report_state(cl: ClosedLoop, P: np.ndarray, alpha: float, s: np.ndarray, horizon: int = 100):
    """A :class:`Counterexample` for a given state (e.g. a violation the proof found)."""
    return _report(cl, P, alpha, s, horizon)


__all__ = [
    "Counterexample",
    "falsify",
    "in_set",
    "on_level",
    "ratio",
    "refine",
    "report_state",
    "scan_levels",
]
