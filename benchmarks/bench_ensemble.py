"""Stacked-ensemble training against one run per member, on the paper's D (prints JSON).

    python benchmarks/bench_ensemble.py [--seeds 0 1 2] [--controllers no7] [--epochs 20]
                                        [--cache-dir .cache/pimpcs] [--kernels torch compiled]

Members are every controller x every seed (default: No. 7, seeds 0-2; the ablation's job:
``--controllers no1 no2 no3 no4 --seeds 0 1 2 3 4``). Trains each member alone (``train``),
then one ensemble per controller (its seeds: the previous ``ablation_ensemble``) when there
are several controllers, then all members as one ensemble (``train_together``), in this
process, ``--repeats`` times in alternation so all see the same machine load. Reports the wall
time of each, the speed-ups, and the largest difference between the ensemble members' and the
separate models' outputs on D. Each of ``--kernels`` (``train.kernel``: torch's autograd, the
compiled step) runs all of this, alternating, and the compiled step's speed-up over torch's is
reported per mode.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from pimpcs.config import build_spec
from pimpcs.learn.auxiliary import sample_aux
from pimpcs.learn.train import train
from pimpcs.runs.pipeline import prepare, train_together
from pimpcs.util.cache import ArtifactCache

CONF = Path(__file__).resolve().parents[1] / "conf"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--controllers", nargs="+", default=["no7"])
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--cache-dir", default=".cache/pimpcs")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--kernels", nargs="+", default=["torch", "compiled"],
                    choices=["torch", "compiled"])  # fmt: skip
    a = ap.parse_args()
    by_controller = {}
    with initialize_config_dir(str(CONF), version_base=None):
        for c in a.controllers:
            cfg = compose(
                "config",
                [
                    f"controller={c}",
                    f"train.epochs={a.epochs}",
                    "train.threads=1",
                    f"cache_dir={Path(a.cache_dir).resolve()}",
                ],
            )
            spec = build_spec(cfg)
            by_controller[c] = [replace(spec, seed=s) for s in a.seeds]
    specs = [sp for group in by_controller.values() for sp in group]
    prep = prepare(specs[0], ArtifactCache(specs[0].foundation.cache_dir))
    p, x = specs[0].foundation.system, torch.as_tensor(prep.d.s, dtype=torch.float32)

    def with_kernel(sps: list, k: str) -> list:
        return [replace(sp, train=replace(sp.train, kernel=k)) for sp in sps]

    times = {k: {"one_by_one": [], "per_controller": [], "together": []} for k in a.kernels}
    diff = dict.fromkeys(a.kernels, 0.0)
    for _ in range(a.repeats):
        for k in a.kernels:
            t0 = time.perf_counter()
            alone = []
            for sp in with_kernel(specs, k):
                aux = sample_aux(prep.d.s, sp.aux, sp.seed, p) if sp.loss_set.uses_aux else None
                P = prep.fit.P if sp.loss_set.needs_P else None
                alone.append(train(prep.d, p, sp.loss_set, sp.model, sp.train, sp.seed, P, aux,
                                   show_progress=False))  # fmt: skip
            times[k]["one_by_one"].append(time.perf_counter() - t0)
            if len(by_controller) > 1:
                t0 = time.perf_counter()
                for group in by_controller.values():
                    train_together(with_kernel(group, k), prep)
                times[k]["per_controller"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            together = train_together(with_kernel(specs, k), prep)
            times[k]["together"].append(time.perf_counter() - t0)
            with torch.no_grad():
                for r1, (r2, _) in zip(alone, together):
                    diff[k] = max(diff[k], float((r1.model(x) - r2.model(x)).abs().max()))
    n = len(specs) * a.epochs
    out = {
        "benchmark": "ensemble_training",
        "controllers": {c: g[0].loss_set.name for c, g in by_controller.items()},
        "n_dataset": len(prep.d),
        "seeds": a.seeds,
        "members": len(specs),
        "epochs": a.epochs,
    }
    for k in a.kernels:
        best = {m: min(v) for m, v in times[k].items() if v}
        out[k] = {
            **{f"{m}_s": v for m, v in best.items()},
            **{
                f"speedup_{m}": best["one_by_one"] / v for m, v in best.items() if m != "one_by_one"
            },  # fmt: skip
            "max_abs_output_diff": diff[k],
            **{f"per_model_epoch_ms_{m}": 1e3 * v / n for m, v in best.items()},
        }
    if {"torch", "compiled"} <= set(a.kernels):
        out["compiled_over_torch"] = {
            m: min(times["torch"][m]) / min(times["compiled"][m])
            for m in times["torch"]
            if times["torch"][m]
        }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
