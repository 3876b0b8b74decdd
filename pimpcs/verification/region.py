"""The largest provable region: falsification picks the band of levels worth trying, then
shells ``[c_0, c_1], [c_1, c_2], ...`` (``c_{k+1} = rho c_k``) are proved outward by
:func:`~pimpcs.verification.search.prove_shell` until one fails, whose upper level is then
bisected (in log scale) a few times.

What the shells prove together (``c_0`` the inner level, ``c_K`` the proved level): every
``s`` with ``c_0 <= V(s) <= c_K`` has ``V(F(s)) <= (1-alpha) V(s)``, and ``{V <= c_0}`` maps
into ``{V <= c_1}``. So ``{V <= c_K}`` is forward invariant, every trajectory from it enters
``{V <= c_0}`` within ``log(c_0/V(s_0)) / log(1-alpha)`` periods and never leaves
``{V <= c_1}`` afterwards (ultimate boundedness; asymptotic stability of the origin itself would
need ``F(0) = 0``, which a network with ``pi(0) != 0`` does not have).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from pimpcs.verification.ball import BallProof, prove_ball
from pimpcs.verification.enclosure import ClosedLoop, quad
from pimpcs.verification.falsify import Counterexample, falsify, report_state, scan_levels
from pimpcs.verification.frame import Frame, make_frame
from pimpcs.verification.search import Shell, prove_shell

log = logging.getLogger(__name__)
METHOD = (
    "a ball around the centre from one bound of the linearisation's remainder (the induced "
    "P-norm of [dF/ds] - A over sub-boxes), then "
    "branch-and-bound over boxes in whitened coordinates; sound interval bounds (numpy "
    "float64, outward rounding) of V(F(s)) - (1-alpha) V(s): the least of the mean-value, "
    "second-order and linearised forms (forward-mode interval gradients through the clip and "
    "the RK4 substeps, the network's Jacobian applied through dF/du over its hidden units)"
)


@dataclass
class RegionProof:
    level: float  # c_K: the proved level (0 when nothing was proved)
    inner_level: float  # c_0
    alpha: float
    P: np.ndarray
    shells: list[Shell]
    wall_s: float
    boxes: int
    scan: dict = field(default_factory=dict)
    falsified: Counterexample | None = None  # the worst state found above the proved level
    failure: str = ""
    history: list[dict] = field(default_factory=list)  # per shell: levels, boxes, seconds, ok
    frame: Frame | None = None  # the boxes' coordinates (None: z = s - s* itself)
    ball: BallProof | None = None  # the ball around the centre (ball.py), when it holds

    @property
    def inner_image_level(self) -> float:
        if self.ball is not None and self.ball.ok:  # {V <= c_in} maps into itself
            return self.ball.inner_level
        return self.shells[0].inner_image if self.shells else float("nan")

    @property
    def proved(self) -> bool:
        return bool(self.shells) or (self.ball is not None and self.ball.ok)


def choose_band(
    cl: ClosedLoop, P: np.ndarray, alpha: float, c_top: float, n_dir: int = 256, seed: int = 0
):
    """``(c_in, c_max, scan)``: sampled ``V(F)/V`` on 40 levels from ``1e-8 c_top`` to
    ``c_top``; the widest run of levels without a sampled violation, its lower end moved up
    one level (margin) and its upper end the first violating level."""
    levels = np.geomspace(c_top * 1e-8, c_top, 41)
    worst = scan_levels(cl, P, levels, n_dir=n_dir, seed=seed)
    good = worst <= (1 - alpha) * (1 - 1e-9)
    best, cur = (0, 0), None
    for i, g in enumerate(good):
        if g and cur is None:
            cur = i
        if (not g or i == len(good) - 1) and cur is not None:
            end = i if g else i - 1
            if end - cur > best[1] - best[0]:
                best = (cur, end)
            cur = None
    lo_i, hi_i = best
    if not good[lo_i]:
        return None, None, {"levels": levels.tolist(), "worst_ratio": worst.tolist()}
    c_in = levels[min(lo_i + 1, hi_i)] if lo_i > 0 else levels[0]
    c_max = levels[hi_i + 1] if hi_i + 1 < len(levels) else levels[-1]
    return float(c_in), float(c_max), {"levels": levels.tolist(), "worst_ratio": worst.tolist()}


@dataclass
class _Outward:
    """The shells proved outward and what their proofs met."""

    shells: list[Shell] = field(default_factory=list)
    history: list[dict] = field(default_factory=list)
    boxes: int = 0
    failure: str = ""
    counterexample: np.ndarray | None = None  # the last shell failure's violation


def _near_inner_end(cex: np.ndarray | None, P: np.ndarray, a: float, b: float) -> bool:
    """A violation nearer the shell's inner level than its outer one (in log scale)."""
    return cex is not None and quad(cex, P) < np.sqrt(a * b)


def _prove_outward(
    cl: ClosedLoop, P: np.ndarray, alpha: float, c_in: float, c_max: float, rho: float,
    refine: int, max_boxes: int, batch: int, time_limit: float, t0: float, fr: Frame | None,
    inner_done: bool = False,
) -> _Outward:  # fmt: skip
    """Shells ``[c_in, rho c_in], ...`` up to ``c_max`` proved outward (:func:`prove_shell`):
    the inner level raised (x rho, up to 4 times) while the innermost shell fails on a
    violation near it; a failed shell's step square-rooted up to ``refine`` times; the time
    limit counted from ``t0``. ``inner_done``: ``{V <= c_in}`` is already proved to map into
    itself (the ball), so no shell is the innermost one and ``c_in`` stays."""
    out = _Outward()
    a, tries_in = c_in, 0
    step = rho
    left = refine
    while a < c_max * (1 - 1e-12):
        b = min(a * step, c_max)
        remaining = time_limit - (time.perf_counter() - t0)
        if remaining <= 0:
            out.failure = f"time limit {time_limit:.0f} s"
            break
        res = prove_shell(
            cl, P, alpha, a, b, innermost=not out.shells and not inner_done, max_boxes=max_boxes,
            batch=batch,
            time_limit=remaining, frame=fr,
        )  # fmt: skip
        out.boxes += res.boxes
        out.history.append({"a": a, "b": b, "ok": res.ok, "boxes": res.boxes,
                            "wall_s": res.wall_s, "reason": res.reason})  # fmt: skip
        log.info("shell [%.4g, %.4g]: %s, %d boxes, %.1f s %s", a, b,
                 "proved" if res.ok else "failed", res.boxes, res.wall_s, res.reason)  # fmt: skip
        if res.ok:
            out.shells.append(res.shell)
            a = b  # keep the step: after a failure the boundary is near
            continue
        if res.counterexample is not None:
            out.counterexample = res.counterexample
        first = not out.shells and not inner_done
        if first and tries_in < 4 and _near_inner_end(res.counterexample, P, a, b):
            a, tries_in = a * rho, tries_in + 1  # a violation near the inner end
            continue
        if left <= 0:
            out.failure = res.reason
            break
        left -= 1
        step = np.sqrt(step)
        out.failure = res.reason
    return out


def prove_region(
    cl: ClosedLoop,
    P: np.ndarray,
    alpha: float = 1e-3,
    *,
    c_in: float | None = None,
    c_max: float | None = None,
    c_top: float = 1e3,
    rho: float = 4.0,
    refine: int = 3,
    max_boxes: int = 2_000_000,
    time_limit: float = 600.0,
    batch: int = 4096,
    seed: int = 0,
    frame: str = "whitened",
    ball_k: int = 4,
) -> RegionProof:
    """Prove the largest level it can (see the module docstring): ``c_in`` / ``c_max`` default
    to :func:`choose_band`'s; the inner level is raised (x rho, up to 4 times) while the
    innermost shell fails on a violation near it (:func:`_prove_outward`). With the whitened
    frame the ball proof (:mod:`.ball`, ``ball_k`` sub-boxes per axis; 0: off) goes first:
    where it holds, the ball is the innermost set (it maps into itself) and the shells
    continue outward from its level."""
    t0 = time.perf_counter()
    P = np.asarray(P, float)
    scan: dict = {}
    if c_in is None or c_max is None:
        ci, cm, scan = choose_band(cl, P, alpha, c_top, seed=seed)
        if ci is None:
            fx = falsify(cl, P, alpha, c_top * 1e-8, c_top, seed=seed)
            wall = time.perf_counter() - t0
            failure = "no level without a sampled violation"
            return RegionProof(0.0, 0.0, alpha, P, [], wall, 0, scan, fx, failure)
        c_in = ci if c_in is None else c_in
        c_max = cm if c_max is None else c_max
    fr = make_frame(P) if frame == "whitened" else None
    ball = _ball_first(cl, P, alpha, fr, c_max, ball_k, time_limit) if fr is not None else None
    start = ball.level if ball is not None else c_in
    out = _prove_outward(
        cl, P, alpha, start, c_max, rho, refine, max_boxes, batch, time_limit, t0, fr,
        inner_done=ball is not None,
    )  # fmt: skip
    if ball is not None:
        out.boxes += ball.boxes
        out.history.insert(0, {"kind": "ball", "a": ball.inner_level, "b": ball.level,
                               "ok": True, "boxes": ball.boxes, "wall_s": ball.wall_s,
                               "reason": ""})  # fmt: skip
    shells = out.shells
    level = shells[-1].b if shells else (ball.level if ball is not None else 0.0)
    inner = ball.inner_level if ball is not None else (shells[0].a if shells else 0.0)
    top = level if level > 0 else c_in
    if out.counterexample is not None:
        fx = report_state(cl, P, alpha, out.counterexample)
    else:
        fx = falsify(cl, P, alpha, top, max(top * rho, c_max), seed=seed)
    wall = time.perf_counter() - t0
    return RegionProof(
        level, inner, alpha, P, shells, wall, out.boxes, scan, fx, out.failure, out.history, fr,
        ball,
    )  # fmt: skip


def _ball_first(
    cl: ClosedLoop, P: np.ndarray, alpha: float, fr: Frame, c_max: float, k: int,
    time_limit: float,
) -> BallProof | None:  # fmt: skip
    """The ball proof (:func:`.ball.prove_ball`) where it holds, else None (the shells then
    start from ``c_in`` as without it)."""
    if k <= 0:
        return None
    ball = prove_ball(cl, P, alpha, fr, c_max=c_max, k=k, time_limit=time_limit / 4)
    log.info("ball: %s, level %.4g (inner %.4g), %d boxes, %.1f s %s",
             "proved" if ball.ok else "failed", ball.level, ball.inner_level, ball.boxes,
             ball.wall_s, ball.reason)  # fmt: skip
    return ball if ball.ok else None


class UnstableLoop(ValueError):
    """The learned closed loop's linearisation has spectral radius >= 1: no fitted ``P``."""


def fit_closed_loop_P(
    cl: ClosedLoop, Q: np.ndarray | None = None, trace: float | None = None
) -> np.ndarray:
    """``P`` of the learned closed loop's linearisation ``A = dF/ds(s*)`` at its centre:
    ``(A/gamma)' P (A/gamma) - P = -Q`` (``scipy.linalg.solve_discrete_lyapunov``) with
    ``gamma = (1 + rho(A)) / 2``, so ``V(As) <= gamma^2 V(s)``: a decrease margin halfway to the
    best the linearisation allows (``gamma = 1``, the plain ``A'PA - P = -Q``, leaves a margin
    of only ``lambda_min(Q) / lambda_max(P)``, which a slow mode makes tiny); scaled to
    ``trace(P) = nx`` like the run's."""
    A = cl.A_cl()
    Q = np.eye(cl.nx) if Q is None else Q
    rho = float(np.max(np.abs(np.linalg.eigvals(A))))
    if rho >= 1:
        raise UnstableLoop(f"the linearised closed loop has spectral radius {rho:.4g} >= 1: no P")
    gamma = 0.5 * (1 + rho)
    P = scipy.linalg.solve_discrete_lyapunov((A / gamma).T, Q)
    P = 0.5 * (P + P.T)
    return P * ((trace or cl.nx) / np.trace(P))


__all__ = [
    "METHOD",
    "RegionProof",
    "UnstableLoop",
    "choose_band",
    "fit_closed_loop_P",
    "prove_region",
]
