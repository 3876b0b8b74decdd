"""Branch-and-bound proof of the decrease on one shell ``a <= V(s) <= b``, and the shells up to
the largest provable level.

One shell's proof is a bisection tree over the root box ``R`` (in plant coordinates the
bounding box of ``{V <= b}``, 2% larger; in whitened coordinates the cube of half-width
:func:`.frame.level_halfwidth`, certified to contain ``{V <= b}``): every leaf is

- ``OUT``: a sound lower bound of ``V`` over the leaf exceeds ``b``;
- ``IN``: a sound upper bound of ``V`` is below ``a`` (and, for the innermost shell, a sound
  upper bound of ``V(F(s))`` is at most ``b``: ``{V <= a}`` maps into ``{V <= b}``);
- ``DEC``: a sound upper bound of ``g(s) = V(F(s)) - (1-alpha) V(s)`` is ``<= 0``.

The leaves tile ``R`` by construction (each split halves a box at one coordinate), and
``{V <= b}`` lies inside ``R``: certified for the whitened cube (:func:`.frame.contains_level`),
else every leaf touching ``R``'s boundary must be ``OUT`` (``V > b`` there; then the convex
``{V <= b}``, which contains the origin, lies inside ``R``); every state of the shell is in a
leaf that is neither ``OUT`` nor ``IN``, i.e. ``DEC``. Boxes are processed in batches
(vectorised bounds); the one to split is halved along the state whose gradient-enclosure
magnitude times width is largest.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from pimpcs.verification.enclosure import ClosedLoop, decrease_bounds, v_bounds
from pimpcs.verification.frame import contains_level, level_halfwidth, v_bounds_w

log = logging.getLogger(__name__)
DEC, OUT, IN = 0, 1, 2
ROOT_MARGIN = 1.02
SPLIT = "gradient"  # or "widest"


@dataclass
class Shell:
    """One shell's proof: the root box and the bisection tree (node 0 the root; node ``i``
    split at ``dim[i]`` / ``val[i]`` into ``child[i]`` (lower half) and ``child[i] + 1``;
    a leaf has ``dim = -1`` and its ``label``)."""

    a: float
    b: float
    root_lo: np.ndarray
    root_hi: np.ndarray
    dim: np.ndarray
    val: np.ndarray
    child: np.ndarray
    label: np.ndarray
    inner_image: float = 0.0  # the largest bound of V(F) found on the IN leaves (shell 0)
    wall_s: float = 0.0

    @property
    def n_leaves(self) -> int:
        return int((self.dim < 0).sum())


@dataclass
class ShellResult:
    ok: bool
    shell: Shell | None
    reason: str = ""
    counterexample: np.ndarray | None = None
    boxes: int = 0
    wall_s: float = 0.0
    pending: tuple[np.ndarray, np.ndarray] | None = None  # the undecided boxes at a failure


def root_box(P: np.ndarray, b: float) -> tuple[np.ndarray, np.ndarray]:
    """The bounding box of ``{s'Ps <= b}`` enlarged by :data:`ROOT_MARGIN` (need not be exact:
    the proof checks that ``V > b`` on its boundary)."""
    h = np.sqrt(b * np.diag(np.linalg.inv(P))) * ROOT_MARGIN
    return -h, h


@dataclass
class _Tree:
    dim: list = field(default_factory=list)
    val: list = field(default_factory=list)
    child: list = field(default_factory=list)
    label: list = field(default_factory=list)
    n: int = 1

    def record(self, ids, dim, val, child, label):
        self.dim.append((ids, dim))
        self.val.append((ids, val))
        self.child.append((ids, child))
        self.label.append((ids, label))

    def arrays(self):
        out = []
        for parts, dtype, fill in (
            (self.dim, np.int8, -1),
            (self.val, float, 0.0),
            (self.child, np.int64, -1),
            (self.label, np.int8, -1),
        ):
            a = np.full(self.n, fill, dtype=dtype)
            for ids, v in parts:
                a[ids] = v
            out.append(a)
        return out


def _classify(
    cl: ClosedLoop, P: np.ndarray, alpha: float, a: float, b: float, lo: np.ndarray,
    hi: np.ndarray, root: tuple[np.ndarray, np.ndarray], innermost: bool, frame, vb, Pabs,
    contained: bool = False,
) -> tuple[np.ndarray, np.ndarray, float | None, np.ndarray | None]:  # fmt: skip
    """One batch of boxes: ``(labels, split scores, the largest bound of V(F) over its new IN
    boxes or None, a genuine violation or None)``. The bounds of ``V`` decide ``OUT`` (above
    ``b``) and ``IN`` (below ``a``; the innermost shell's IN needs ``V(F)`` too), the decrease
    bounds the rest (:func:`_decrease_labels`); -1: to be split, as is a leaf on the root's
    boundary that is not ``OUT`` (so ``{V <= b}`` lies inside the root), unless ``contained``:
    the root is certified to contain ``{V <= b}`` (whitened frame:
    :func:`.frame.contains_level`)."""
    vl, vh = vb(lo, hi)
    label = np.full(len(lo), -1, np.int8)
    label[vl > b] = OUT
    cand_in = vh < a
    if not innermost:
        label[cand_in & (label < 0)] = IN
    need = label < 0
    score = np.zeros(lo.shape)
    image = None
    if need.any():
        lab, sc, image, cex = _decrease_labels(
            cl, P, alpha, a, b, lo[need], hi[need], cand_in[need], innermost, frame, vb
        )
        label[need] = lab
        if cex is not None:
            return label, score, image, cex
        score[need] = sc
    # a box across a level set is split where V changes most (its outer part then drops
    # out as OUT, its inner part as IN): |dV/ds_j| <= 2 |P| |s| over the box, times width
    across = (vh > b) | ((vl < a) & (not innermost))
    if across.any():
        mag = np.maximum(np.abs(lo[across]), np.abs(hi[across]))
        score[across] += 2.0 * (mag @ Pabs) * (hi[across] - lo[across])
    if not contained:  # else the root box provably contains {V <= b} (frame.contains_level)
        touches = (lo <= root[0]).any(1) | (hi >= root[1]).any(1)
        label[touches & (label != OUT) & (label >= 0)] = -1
    return label, score, image, None


def _decrease_labels(
    cl: ClosedLoop, P: np.ndarray, alpha: float, a: float, b: float, lo: np.ndarray,
    hi: np.ndarray, cand_in: np.ndarray, innermost: bool, frame, vb,
) -> tuple[np.ndarray, np.ndarray | None, float | None, np.ndarray | None]:  # fmt: skip
    """The boxes ``lo``/``hi`` the levels left undecided, labelled by the decrease bounds:
    ``(labels, split scores, the largest bound of V(F) over the new IN boxes, a genuine
    violation)``: ``DEC`` where ``g <= 0`` for sure, ``IN`` (innermost shell) where ``V <= a``
    maps into ``V <= b``, else -1; the scores are the gradient magnitudes times the widths (None
    with a violation); no IN box: None; the violation a box centre in the shell where ``g > 0``
    for sure, in the state's coordinates (None if there is none)."""
    r = decrease_bounds(cl, P, alpha, lo, hi, frame)
    lab = np.full(len(lo), -1, np.int8)
    lab[r["g_hi"] <= 0] = DEC
    image = None
    if innermost:
        ok_in = cand_in & (r["vf_hi"] <= b)
        lab[ok_in] = IN
        if ok_in.any():
            image = float(r["vf_hi"][ok_in].max())
    # a genuine violation: the centre lies in the shell and g > 0 there for sure
    m = 0.5 * lo + 0.5 * hi
    cvl, cvh = vb(m, m)
    bad = (r["g_center_lo"] > 0) & (cvl >= a) & (cvh <= b)
    if bad.any():
        return lab, None, image, m[bad][0] if frame is None else frame.T @ m[bad][0]
    sc = r["gmag"] * (hi - lo)
    return lab, np.where(np.isfinite(sc), sc, 0.0), image, None


def _bisect(
    lo: np.ndarray, hi: np.ndarray, score: np.ndarray, width0: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Each box halved along its highest-scoring coordinate (:data:`SPLIT`): ``(dim, mid,
    children's lo, children's hi)``, the two halves of box ``i`` at rows ``2i`` and ``2i + 1``;
    None where a box is at floating-point resolution (its midpoint not strictly inside)."""
    w = hi - lo
    sc = (score + 1e-12 * w / width0) if SPLIT == "gradient" else w / width0
    d = np.argmax(sc, 1)
    rows = np.arange(len(d))
    mid = 0.5 * lo[rows, d] + 0.5 * hi[rows, d]
    if not ((mid > lo[rows, d]) & (mid < hi[rows, d])).all():
        return None
    lo_a, hi_a = lo.copy(), hi.copy()
    hi_a[rows, d] = mid
    lo_b, hi_b = lo.copy(), hi.copy()
    lo_b[rows, d] = mid
    kid_lo = np.stack([lo_a, lo_b], 1).reshape(-1, lo.shape[1])
    kid_hi = np.stack([hi_a, hi_b], 1).reshape(-1, lo.shape[1])
    return d, mid, kid_lo, kid_hi


def prove_shell(
    cl: ClosedLoop,
    P: np.ndarray,
    alpha: float,
    a: float,
    b: float,
    innermost: bool,
    max_boxes: int = 2_000_000,
    batch: int = 4096,
    time_limit: float = np.inf,
    frame=None,
) -> ShellResult:
    """Prove the decrease on ``a <= V <= b`` (and, if ``innermost``, that ``{V <= a}`` maps into
    ``{V <= b}``) by branch and bound; fails on a genuine violation at a box centre, on the
    box budget or on the time limit."""
    t0 = time.perf_counter()
    if frame is None:
        lo0, hi0 = root_box(P, b)
    else:  # {V <= b} lies in [-h, h]^n: no leaf need be OUT on the root's boundary
        h = level_halfwidth(frame, b) * (1 + 1e-9)
        lo0, hi0 = np.full(len(P), -h), np.full(len(P), h)
    contained = frame is not None and contains_level(frame, b, lo0, hi0)
    Pabs = np.abs(P) if frame is None else np.eye(len(P)) + frame.pw_rad

    def vb(lo, hi):
        return v_bounds(lo, hi, P) if frame is None else v_bounds_w(lo, hi, frame)

    width0 = hi0 - lo0
    tree = _Tree()
    pend_ids, pend_lo, pend_hi = [np.array([0])], [lo0[None]], [hi0[None]]
    evaluated, inner_image = 0, 0.0
    last_log = t0

    lo = hi = np.zeros((0, len(lo0)))

    def fail(reason: str, cex: np.ndarray | None = None) -> ShellResult:
        dt = time.perf_counter() - t0
        pend = (np.concatenate(pend_lo + [lo]), np.concatenate(pend_hi + [hi]))
        return ShellResult(False, None, reason, cex, evaluated, dt, pend)

    while pend_ids:
        ids, lo, hi = _take(pend_ids, pend_lo, pend_hi, batch)
        evaluated += len(ids)
        if evaluated > max_boxes:
            return fail(f"box budget {max_boxes} exhausted at levels [{a:.4g}, {b:.4g}]")
        if time.perf_counter() - t0 > time_limit:
            return fail(f"time limit {time_limit:.0f} s at levels [{a:.4g}, {b:.4g}]")
        if time.perf_counter() - last_log > 30:
            last_log = time.perf_counter()
            queued = sum(len(x) for x in pend_ids) + len(ids)
            rate = evaluated / (last_log - t0)
            log.info("shell [%.4g, %.4g]: %d boxes, %d queued, %.0f boxes/s", a, b, evaluated,
                     queued, rate)  # fmt: skip
        label, score, image, cex = _classify(
            cl, P, alpha, a, b, lo, hi, (lo0, hi0), innermost, frame, vb, Pabs, contained
        )
        if image is not None:
            inner_image = max(inner_image, image)
        if cex is not None:
            return fail(f"V does not decrease at a state with V in [{a:.4g}, {b:.4g}]", cex)
        split = label < 0
        tree.record(
            ids, np.full(len(ids), -1, np.int8), np.zeros(len(ids)), np.full(len(ids), -1), label
        )
        if not split.any():
            continue
        halves = _bisect(lo[split], hi[split], score[split], width0)
        if halves is None:
            return fail("boxes at floating-point resolution: not provable")
        d, mid, kid_lo, kid_hi = halves
        first = tree.n + 2 * np.arange(len(d))
        tree.n += 2 * len(d)
        tree.record(ids[split], d.astype(np.int8), mid, first, np.full(len(d), -1, np.int8))
        pend_ids.append(np.stack([first, first + 1], 1).ravel())
        pend_lo.append(kid_lo)
        pend_hi.append(kid_hi)
    dim, val, child, label = tree.arrays()
    dt = time.perf_counter() - t0
    sh = Shell(a, b, lo0, hi0, dim, val, child, label, inner_image, dt)
    return ShellResult(True, sh, "", None, evaluated, dt)


def _take(ids_q: list, lo_q: list, hi_q: list, batch: int):
    """Up to ``batch`` pending boxes, newest first (depth first keeps the queue short)."""
    ids, lo, hi = ids_q.pop(), lo_q.pop(), hi_q.pop()
    if len(ids) > batch:
        ids_q.append(ids[batch:])
        lo_q.append(lo[batch:])
        hi_q.append(hi[batch:])
        ids, lo, hi = ids[:batch], lo[:batch], hi[:batch]
    return ids, lo, hi


__all__ = ["DEC", "IN", "OUT", "Shell", "ShellResult", "prove_shell", "root_box"]
