"""The verifier's speed: one controller's proof, boxes per second, and how the time grows with
the level.

    python benchmarks/bench_verify.py --controller-dir DIR [--time-limit 600] [--growth 4]
    python benchmarks/bench_verify.py --tiny          # a 2-state closed loop (smoke test)

Prints JSON: ``proof`` (:func:`pimpcs.verification.verify_controller_dir` with the closed
loop's own ``P``: level, inner level, boxes, leaves, seconds, boxes per second, per shell),
and ``growth``: single shells ``[c, 2c]`` proved from scratch at ``--growth`` levels
``c`` (geometric from the inner level), each under ``--shell-limit`` seconds, with boxes,
seconds and whether it closed. Wall-clock on this machine (load from other users shows).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def tiny_loop():
    """A 2-state unstable plant under a saturated linear controller (tests' closed form)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_verification import Decoupled

    from pimpcs.verification.enclosure import ClosedLoop, Network

    return ClosedLoop(Decoupled(), Network.linear(np.diag([-2.0, -3.0])), 10), np.diag([1.0, 2.0])


def growth(cl, P, levels, limit: float) -> list[dict]:
    from pimpcs.verification.frame import make_frame
    from pimpcs.verification.search import prove_shell

    fr = make_frame(P)
    out = []
    for c in levels:
        r = prove_shell(cl, P, 1e-3, c, 2 * c, innermost=False, time_limit=limit, frame=fr)
        out.append(
            {
                "a": c,
                "b": 2 * c,
                "proved": r.ok,
                "boxes": r.boxes,
                "wall_s": round(r.wall_s, 2),
                "boxes_per_s": round(r.boxes / max(r.wall_s, 1e-9), 1),
                "reason": r.reason,
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--controller-dir", type=Path)
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--time-limit", type=float, default=600.0)
    ap.add_argument("--growth", type=int, default=4)
    ap.add_argument("--shell-limit", type=float, default=60.0)
    a = ap.parse_args()
    from pimpcs.verification.controller import verify_controller_dir
    from pimpcs.verification.region import prove_region

    out: dict = {
        "date": datetime.date.today().isoformat(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
    }
    if a.tiny or a.controller_dir is None:
        cl, P = tiny_loop()
        t0 = time.perf_counter()
        pr = prove_region(cl, P, 1e-3, c_in=2e-3, c_max=20.0, refine=4, time_limit=a.time_limit)
        wall = time.perf_counter() - t0
        out["proof"] = {
            "controller": "tiny 2-state closed loop",
            "level": pr.level,
            "inner_level": pr.inner_level,
            "boxes": pr.boxes,
            "wall_s": round(wall, 2),
            "boxes_per_s": round(pr.boxes / wall, 1),
            "shells": [{k: h[k] for k in ("a", "b", "ok", "boxes", "wall_s")} for h in pr.history],
        }
        levels = np.geomspace(2e-3, 0.5, max(a.growth, 1))
    else:
        from pimpcs.verification.enclosure import ClosedLoop, Network
        from pimpcs.verification.loading import load_controller_dir
        from pimpcs.verification.region import fit_closed_loop_P

        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            s = verify_controller_dir(
                a.controller_dir, Path(tmp) / "v", which="fit", time_limit=a.time_limit
            )
            wall = time.perf_counter() - t0
        out["proof"] = {
            "controller": str(a.controller_dir),
            "level": s["level"],
            "inner_level": s["inner_level"],
            "boxes": s["boxes"],
            "leaves": s["leaves"],
            "wall_s": round(wall, 2),
            "boxes_per_s": round(s["boxes"] / max(s["wall_s"], 1e-9), 1),
            "failure": s["failure"],
            "shells": s["shells"],
        }
        system, model, _ = load_controller_dir(a.controller_dir)
        cl = ClosedLoop(system, Network.from_module(model), 10)
        cl = dataclasses.replace(cl, center=cl.fixed_point())
        P = fit_closed_loop_P(cl)
        c0 = s["inner_level"] or 1e-6
        levels = c0 * 2.0 ** np.arange(max(a.growth, 1))
    out["growth"] = growth(cl, P, [float(c) for c in levels], a.shell_limit)
    print(json.dumps(out, indent=2, default=float))


if __name__ == "__main__":
    main()
