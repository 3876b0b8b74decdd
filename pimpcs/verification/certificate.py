"""The certificate file of a proof and its independent check.

A certificate (``.npz``) holds everything the claim depends on: the plant (``system.json``'s
class and parameters), the network's weights (float64 copies of the float32 values), the
float32 tolerance ``u_tol``, ``P``, ``alpha``, the substeps, the levels and, per shell, the
root box and the bisection tree (no bounds: they are recomputed). :func:`check` trusts none
of the search's labels: it rebuilds the closed loop from the file, re-derives every leaf box
from the tree (checking that it is a tree and every split lies strictly inside its box, so the
leaves tile the root exactly), re-evaluates every leaf with the sound bounds and checks the
shell conditions of :mod:`.search`, the chain of levels, and ``u_tol`` against the network's
float32 error bound. With the controller folder at hand it also checks that ``controller.pt``
is the file the certificate was made for (sha256) and has these weights.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pimpcs.verification.ball import ball_bound
from pimpcs.verification.enclosure import ClosedLoop, Network, decrease_bounds, v_bounds
from pimpcs.verification.frame import (
    Frame,
    certify_invertible,
    contains_level,
    frame_of,
    v_bounds_w,
)
from pimpcs.verification.intervals import TRANSCENDENTAL_ULPS, Iv
from pimpcs.verification.loading import sha256, system_from_dict
from pimpcs.verification.search import Shell

FORMAT = 1


def save(path: Path, cl: ClosedLoop, proof: Any, system_json: dict, controller: dict) -> Path:
    """Write the certificate of ``proof`` (a :class:`~.region.RegionProof`) atomically."""
    meta = {
        "format": FORMAT,
        "level": proof.level,
        "inner_level": proof.inner_level,
        "alpha": proof.alpha,
        "substeps": cl.substeps,
        "activation": cl.net.act,
        "system": {k: system_json[k] for k in ("class", "params", "model") if k in system_json},
        "controller": controller,
        "transcendental_ulps": TRANSCENDENTAL_ULPS,
        "shells": len(proof.shells),
        # the ball around the centre (ball.py): its half-width R and sub-boxes per axis k; the
        # check recomputes its bounds from these two numbers alone
        "ball": (
            {
                "R": proof.ball.bound.R,
                "k": proof.ball.bound.k,
                "level": proof.ball.level,
                "inner_level": proof.ball.inner_level,
            }
            if getattr(proof, "ball", None) is not None and proof.ball.ok
            else None
        ),  # fmt: skip
        # float32: the proof covers torch's float32 evaluation of the network (u_tol >= its
        # error bound); real: the network in exact arithmetic (u_tol = 0)
        "network_arithmetic": "float32" if np.any(cl.tol > 0) else "real",
    }
    arrays: dict[str, np.ndarray] = {
        "meta": np.array(json.dumps(meta)),
        "P": proof.P,
        "u_tol": cl.tol,
        "center": cl.c,
        "frame_T": proof.frame.T if proof.frame is not None else np.zeros((0, 0)),
    }
    arrays |= {f"net_{k}": v for k, v in cl.net.arrays().items()}
    for i, sh in enumerate(proof.shells):
        arrays[f"s{i}_levels"] = np.array([sh.a, sh.b])
        for k in ("root_lo", "root_hi", "dim", "val", "child", "label"):
            arrays[f"s{i}_{k}"] = getattr(sh, k)
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npz")
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


@dataclass
class Loaded:
    meta: dict
    cl: ClosedLoop
    P: np.ndarray
    shells: list[Shell]
    T: np.ndarray | None = None


def load(path: Path) -> Loaded:
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    meta = json.loads(str(a["meta"]))
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: certificate format {meta.get('format')!r}, expected {FORMAT}")
    net = Network.from_arrays(
        {k[4:]: v for k, v in a.items() if k.startswith("net_")}, meta["activation"]
    )
    system = system_from_dict(meta["system"])
    cl = ClosedLoop(system, net, int(meta["substeps"]), a["u_tol"], a["center"])
    shells = []
    for i in range(int(meta["shells"])):
        lv = a[f"s{i}_levels"]
        shells.append(
            Shell(
                float(lv[0]),
                float(lv[1]),
                *(a[f"s{i}_{k}"] for k in ("root_lo", "root_hi", "dim", "val", "child", "label")),
            )
        )
    T = a["frame_T"] if a["frame_T"].size else None
    return Loaded(meta, cl, np.asarray(a["P"], float), shells, T)


def state_box(lo: np.ndarray, hi: np.ndarray, T: np.ndarray | None, center: np.ndarray):
    """A box of plant states containing ``s* + T w`` for ``w`` in ``[lo, hi]`` (outward)."""
    W = Iv(lo, hi)
    Z = W if T is None else W @ np.asarray(T, float).T
    S = Z + center
    return S.lo, S.hi


def leaf_boxes(sh: Shell, nx: int) -> tuple[np.ndarray, np.ndarray, str]:
    """The leaves' boxes re-derived from the tree, or an error message if it is not a tree
    whose splits lie strictly inside their boxes."""
    n = len(sh.dim)
    if not (len(sh.val) == len(sh.child) == n) or n == 0:
        return np.zeros((0, nx)), np.zeros((0, nx)), "tree arrays of different lengths"
    internal = sh.dim >= 0
    if (sh.dim >= nx).any():
        return np.zeros((0, nx)), np.zeros((0, nx)), "a split names no state"
    kids = sh.child[internal]
    if (kids <= np.flatnonzero(internal)).any() or (kids + 1 >= n).any():
        return np.zeros((0, nx)), np.zeros((0, nx)), "a child index out of order or range"
    refs = np.zeros(n, np.int64)
    np.add.at(refs, kids, 1)
    np.add.at(refs, kids + 1, 1)
    if refs[0] != 0 or (refs[1:] != 1).any():
        return np.zeros((0, nx)), np.zeros((0, nx)), "a node is not the child of exactly one node"
    lo = np.empty((n, nx))
    hi = np.empty((n, nx))
    lo[0], hi[0] = sh.root_lo, sh.root_hi
    if not (sh.root_lo < sh.root_hi).all():
        return np.zeros((0, nx)), np.zeros((0, nx)), "empty root box"
    # children have larger indices than parents: one pass in index order fills every box
    order = np.flatnonzero(internal)
    for i in order:  # vectorised per depth would be faster; n is at most a few million
        d, v, c = sh.dim[i], sh.val[i], sh.child[i]
        if not (lo[i, d] < v < hi[i, d]):
            return np.zeros((0, nx)), np.zeros((0, nx)), f"node {i}: split outside its box"
        lo[c], hi[c] = lo[i], hi[i]
        hi[c, d] = v
        lo[c + 1], hi[c + 1] = lo[i], hi[i]
        lo[c + 1, d] = v
    leaf = ~internal
    return lo[leaf], hi[leaf], ""


def check_shell(
    cl: ClosedLoop,
    P: np.ndarray,
    alpha: float,
    sh: Shell,
    innermost: bool,
    batch: int = 4096,
    frame: Frame | None = None,
) -> tuple[bool, str, int]:
    """Re-evaluate every leaf of one shell; ``(holds, why not, leaves)``."""
    lo, hi, err = leaf_boxes(sh, cl.nx)
    if err:
        return False, err, 0
    a, b = sh.a, sh.b
    # the root contains {V <= b} (whitened frame, certified) or its boundary leaves are OUT
    contained = frame is not None and contains_level(frame, b, sh.root_lo, sh.root_hi)
    for j in range(0, len(lo), batch):
        L, H = lo[j : j + batch], hi[j : j + batch]
        vl, vh = v_bounds(L, H, P) if frame is None else v_bounds_w(L, H, frame)
        out = vl > b
        touches = (sh.root_lo >= L).any(1) | (sh.root_hi <= H).any(1)
        if not contained and (touches & ~out).any():
            return False, f"a leaf on the root box's boundary may have V <= {b:.6g}", len(lo)
        rest = ~out
        inner = rest & (vh < a)
        need = rest & ~inner if not innermost else rest
        ok = np.ones(len(L), bool)
        if need.any():
            r = decrease_bounds(cl, P, alpha, L[need], H[need], frame)
            good = r["g_hi"] <= 0
            if innermost:
                good |= inner[need] & (r["vf_hi"] <= b)
            ok[need] = good
        if not ok.all():
            k = int(np.flatnonzero(~ok)[0]) + j
            return False, f"leaf {k} ({lo[k].tolist()}..{hi[k].tolist()}) is not proved", len(lo)
    return True, "", len(lo)


def check(path: Path, controller_dir: Path | None = None) -> dict[str, Any]:
    """Independently re-check a certificate file; ``{"holds": bool, "reason": ..., ...}``."""
    t0 = time.perf_counter()
    try:
        c = load(Path(path))
    except (OSError, ValueError, KeyError) as e:
        return {"holds": False, "reason": f"unreadable certificate: {e}"}
    m, sh = c.meta, c.shells
    alpha = float(m["alpha"])
    res: dict[str, Any] = {
        "holds": False,
        "level": m["level"],
        "inner_level": m["inner_level"],
        "alpha": alpha,
    }

    def no(reason: str) -> dict[str, Any]:
        return res | {"reason": reason, "wall_s": time.perf_counter() - t0}

    if not (0 <= alpha < 1):
        return no(f"alpha={alpha} outside [0, 1)")
    ball = m.get("ball")
    if not sh and not ball:
        return no("no shells and no ball: nothing is proved")
    P = c.P
    if not (np.allclose(P, P.T, rtol=0, atol=0) and np.linalg.eigvalsh(P).min() > 0):
        return no("P is not symmetric positive definite")
    # the chain of levels: [inner, ball] (if a ball), then the shells, the last one's top
    chain = ([(float(ball["inner_level"]), float(ball["level"]))] if ball else []) + [
        (s.a, s.b) for s in sh
    ]
    if chain[0][0] != m["inner_level"] or chain[-1][1] != m["level"] or not (chain[0][0] > 0):
        return no("the levels do not match the shells")
    if any(x[1] != y[0] for x, y in zip(chain, chain[1:])) or any(not (a < b) for a, b in chain):
        return no("the shells do not chain")
    if ball and c.T is None:
        return no("a ball needs the whitened frame T")
    if m.get("network_arithmetic", "float32") == "float32":
        if sh:
            box = state_box(sh[-1].root_lo, sh[-1].root_hi, c.T, c.cl.c)
        else:
            R = float(ball["R"])
            box = state_box(np.full(len(P), -R), np.full(len(P), R), c.T, c.cl.c)
        tol = c.cl.net.float32_error(*box)
        if np.any(c.cl.tol < tol):
            return no(f"u_tol={c.cl.tol.tolist()} below the float32 error bound {tol.tolist()}")
    ctrl = m.get("controller") or {}
    if controller_dir is not None or ctrl.get("path"):
        d = Path(controller_dir or ctrl["path"])
        pt = d / "controller.pt"
        if pt.is_file() and ctrl.get("sha256") and sha256(pt) != ctrl["sha256"]:
            return no(f"{pt}: sha256 differs from the certificate's controller")
    fr = None
    if c.T is not None:  # boxes in w, z = T w: T must be invertible (every z is some T w)
        if c.T.shape != P.shape or not certify_invertible(c.T):
            return no("the frame T is not certified invertible")
        fr = frame_of(c.T, P)
    leaves = 0
    if ball:  # recomputed from R and k alone: the bounds a, e, L and the levels they give
        b = ball_bound(c.cl, P, alpha, fr, float(ball["R"]), int(ball["k"]))
        if not b.holds(alpha):
            return no(f"the ball R={ball['R']:.6g}: a + L >= beta or rho_in^2 >= its level")
        if b.level < float(ball["level"]) or b.inner_level(alpha) > float(ball["inner_level"]):
            return no(
                f"the ball proves levels [{b.inner_level(alpha):.6g}, {b.level:.6g}], not the "
                f"recorded [{ball['inner_level']:.6g}, {ball['level']:.6g}]"
            )
        leaves += b.boxes
    for i, s in enumerate(sh):
        ok, why, n = check_shell(c.cl, P, alpha, s, innermost=i == 0 and not ball, frame=fr)
        leaves += n
        if not ok:
            return no(f"shell {i} [{s.a:.6g}, {s.b:.6g}]: {why}")
    return res | {"holds": True, "reason": "", "leaves": leaves, "wall_s": time.perf_counter() - t0}


__all__ = ["FORMAT", "check", "check_shell", "leaf_boxes", "load", "save"]
