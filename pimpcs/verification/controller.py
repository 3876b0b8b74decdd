"""Verify an exported controller: the run's ``P`` and a ``P`` fitted to the learned closed loop,
each proved as far as it goes, certificates written, one summary (what ``python -m
pimpcs.verify`` writes as JSON and what a run logs as ``verify/*``)."""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from pimpcs.verification import certificate
from pimpcs.verification.certificate import state_box
from pimpcs.verification.enclosure import ClosedLoop, Network, quad
from pimpcs.verification.frame import make_frame
from pimpcs.verification.loading import find_P, load_controller_dir, sha256
from pimpcs.verification.region import (
    METHOD,
    RegionProof,
    choose_band,
    fit_closed_loop_P,
    prove_region,
)
from pimpcs.verification.search import root_box

log = logging.getLogger(__name__)
FLOAT32_CAPS = (1e-3, 1e-2, 1e-1, 1.0)  # the float32 proof's caps, times choose_band's c_max


def fraction_inside(states: np.ndarray, P: np.ndarray, level: float) -> float:
    """The share of ``states`` (N, nx) inside the proved set ``{V <= level}``."""
    s = np.asarray(states, float)
    return float((quad(s, P) <= level).mean()) if len(s) else float("nan")


def fraction_proved(states: np.ndarray, summary: dict[str, Any]) -> float:
    """The share of plant states (N, nx) inside the proved set of a
    :func:`verify_controller_dir` summary (``V`` centred at its ``center``):
    ``verify/fraction_of_D`` for D's states, or per scenario for its visited states."""
    c = np.asarray(summary["center"], float)
    P = np.asarray(summary["P"], float)
    return fraction_inside(np.asarray(states, float) - c, P, float(summary["level"]))


def log_volume(P: np.ndarray, level: float) -> float:
    """``log`` of the volume of ``{s'Ps <= level}`` up to the unit ball's constant (compares
    proved sets of different ``P``)."""
    if level <= 0:
        return -np.inf
    n = P.shape[0]
    return 0.5 * n * np.log(level) - 0.5 * np.linalg.slogdet(P)[1]


def prove_with(
    cl0: ClosedLoop, P: np.ndarray, alpha: float, float32: bool, time_limit: float, **kw: Any
) -> tuple[ClosedLoop, RegionProof]:
    """Choose the band, set ``u_tol`` (float32) over the largest root box, prove."""
    t0 = time.perf_counter()
    c_in, c_max = kw.pop("c_in", None), kw.pop("c_max", None)
    if c_in is None or c_max is None:
        ci, cm, scan = choose_band(cl0, P, alpha, kw.get("c_top", 1e3), seed=kw.get("seed", 0))
        if ci is None:
            pr = prove_region(cl0, P, alpha, time_limit=time_limit, **kw)
            return cl0, pr
        c_in = ci if c_in is None else c_in
        c_max = cm if c_max is None else c_max
    if not float32:
        left = time_limit - (time.perf_counter() - t0)
        return cl0, prove_region(cl0, P, alpha, c_in=c_in, c_max=c_max, time_limit=left, **kw)
    # float32: u_tol bounds the network's float32 error over the largest root box the proof
    # may use, and it grows with that box (default controller: 1.7e-5 N at V <= 3e-5, 9.5e-5
    # at V <= 0.04) while near the centre the decrease has room for a perturbation of only
    # ~ (1 - sqrt(1 - alpha - mu)) |z|: so caps from FLOAT32_CAPS[0] c_max upwards (x10), each
    # with its own u_tol, for as long as the proof reaches its cap; the largest proved level
    T = make_frame(P).T if kw.get("frame", "whitened") == "whitened" else None
    best: tuple[ClosedLoop, RegionProof] | None = None
    caps = [c_max * f for f in FLOAT32_CAPS if c_max * f > 1.5 * c_in] or [c_max]
    for cap in caps:
        left = time_limit - (time.perf_counter() - t0)
        if left <= 0 and best is not None:
            break
        lo, hi = root_box(np.eye(len(P)) if T is not None else P, cap)
        cl = dataclasses.replace(cl0, u_tol=cl0.net.float32_error(*state_box(lo, hi, T, cl0.c)))
        pr = prove_region(cl, P, alpha, c_in=c_in, c_max=cap, time_limit=max(left, 1.0), **kw)
        log.info("float32 cap %.4g (u_tol %s): level %.4g", cap, cl.tol.tolist(), pr.level)
        if best is None or pr.level > best[1].level:
            best = (cl, pr)
        if pr.level < 0.5 * cap:  # stopped below its cap: a larger one will not do better
            break
    return best  # type: ignore[return-value]  # caps is never empty


def summarize(pr: RegionProof, cl: ClosedLoop, states: np.ndarray | None) -> dict[str, Any]:
    out = {
        "level": pr.level,
        "inner_level": pr.inner_level,
        "inner_image_level": pr.inner_image_level if pr.proved else None,
        "alpha": pr.alpha,
        "P": pr.P.tolist(),
        "boxes": pr.boxes,
        "leaves": int(sum(s.n_leaves for s in pr.shells)),
        "wall_s": pr.wall_s,
        "log_volume": log_volume(pr.P, pr.level),
        "u_tol": cl.tol.tolist(),
        "center": cl.c.tolist(),
        "failure": pr.failure,
        "ball": (
            {
                "level": pr.ball.level,
                "inner_level": pr.ball.inner_level,
                "R": pr.ball.bound.R,
                "k": pr.ball.bound.k,
                "a": pr.ball.bound.a,
                "e": pr.ball.bound.e,
                "L": pr.ball.bound.L,
                "wall_s": pr.ball.wall_s,
                "boxes": pr.ball.boxes,
            }
            if pr.ball is not None
            else None
        ),  # fmt: skip
        "shells": [
            {k: (float(v) if isinstance(v, np.floating) else v) for k, v in h.items()}
            for h in pr.history
        ],
        "falsification": pr.falsified.as_dict() if pr.falsified is not None else None,
    }
    if states is not None:
        out["fraction_of_D"] = fraction_inside(states - cl.c, pr.P, pr.level)
    return out


def verify_controller_dir(
    controller_dir: Path,
    cert_base: Path,
    which: str = "both",
    alpha: float = 1e-3,
    substeps: int = 10,
    time_limit: float = 600.0,
    max_boxes: int = 2_000_000,
    c_in: float | None = None,
    c_max: float | None = None,
    float32: bool = True,
    dataset: Path | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Prove with the run's ``P`` and/or the fitted one; write ``<cert_base>.<name>.cert.npz``
    for each proof; return the summary (the best by proved volume at the top level)."""
    t0 = time.perf_counter()
    d = Path(controller_dir)
    system, model, sysd = load_controller_dir(d)
    net = Network.from_module(model)
    cl0 = ClosedLoop(system, net, substeps)
    cl0 = dataclasses.replace(cl0, center=cl0.fixed_point())
    Ps: dict[str, tuple[np.ndarray, str]] = {}
    if which in ("run", "both"):
        P, src = find_P(d)
        if P is not None:
            Ps["run"] = (P, src)
        elif which == "run":
            raise FileNotFoundError(f"controller_dir={d}: no P.npy / P.json / safety_filter.P")
    if which in ("fit", "both"):
        Ps["fit"] = (fit_closed_loop_P(cl0), "discrete Lyapunov equation of dF/ds(0), Q = I")
    states = np.load(dataset)["s"] if dataset is not None else None
    ctrl = {"path": str(d.resolve()), "sha256": sha256(d / "controller.pt")}
    results: dict[str, Any] = {}
    for i, (name, (P, src)) in enumerate(Ps.items()):
        left = time_limit - (time.perf_counter() - t0)
        budget = left / (len(Ps) - i)
        cl, pr = prove_with(
            cl0, P, alpha, float32, budget, c_in=c_in, c_max=c_max, max_boxes=max_boxes, seed=seed
        )
        r = summarize(pr, cl, states) | {"P_source": src}
        if pr.proved:
            path = Path(f"{cert_base}.{name}.cert.npz")
            certificate.save(path, cl, pr, sysd, ctrl)
            r["certificate"] = str(path)
        else:
            r["certificate"] = None
        results[name] = r
        log.info(
            "P=%s: level %.4g (inner %.4g), %d boxes, %.1f s",
            name,
            pr.level,
            pr.inner_level,
            pr.boxes,
            pr.wall_s,
        )
    best = max(results, key=lambda k: results[k]["log_volume"])
    top = dict(results[best])
    top.update(
        {
            "P_used": best,
            "method": METHOD,
            "wall_s": time.perf_counter() - t0,
            "controller_dir": str(d),
            "substeps": substeps,
            "proves_more": best if len(results) > 1 else None,
            "results": results,
            "claim": (
                "for every s with inner_level <= V(s) <= level: V(F(s)) <= (1 - alpha) V(s); "
                "{V <= inner_level} maps into {V <= shells[0].b} (into itself where the innermost "
                "set is the ball); V(s) = (s - center)' P "
                "(s - center), F one control "
                "period of the nominal plant (RK4 substeps) under clip(u_e + K s + pi(s))"
            ),
        }
    )
    return top


__all__ = [
    "fraction_inside",
    "fraction_proved",
    "log_volume",
    "prove_with",
    "summarize",
    "verify_controller_dir",
]
