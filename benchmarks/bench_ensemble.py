"""Stacked-ensemble training against one run per seed, on the paper's D (prints JSON).

    python benchmarks/bench_ensemble.py [--seeds 0 1 2] [--epochs 20] [--cache-dir .cache/pimpcs]

Trains the default controller (No. 7: L1, L2, L3~ with the auxiliary set) for each seed alone
(``train``), then all seeds as one ensemble (``train_ensemble``), in this process, twice in
alternation so both see the same machine load. Reports the wall time of each, the speed-up,
and the largest difference between the members' and the separate models' outputs on D.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from pimpcs.experiments.config import build_spec
from pimpcs.experiments.pipeline import prepare, train_together
from pimpcs.learn.auxiliary import sample_aux
from pimpcs.learn.train import train
from pimpcs.util.cache import ArtifactCache

CONF = Path(__file__).resolve().parents[1] / "conf"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--cache-dir", default=".cache/pimpcs")
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    with initialize_config_dir(str(CONF), version_base=None):
        cfg = compose(
            "config",
            [
                f"train.epochs={a.epochs}",
                "train.threads=1",
                f"cache_dir={Path(a.cache_dir).resolve()}",
            ],
        )
    spec = build_spec(cfg)
    from dataclasses import replace

    specs = [replace(spec, seed=s) for s in a.seeds]
    prep = prepare(spec, ArtifactCache(spec.foundation.cache_dir))
    p, x = spec.foundation.dynamics, torch.as_tensor(prep.d.s, dtype=torch.float32)
    alone_s, together_s, diff = [], [], 0.0
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        alone = []
        for sp in specs:
            aux = sample_aux(prep.d.s, sp.aux, sp.seed, p) if sp.loss_set.uses_aux else None
            P = prep.fit.P if sp.loss_set.needs_P else None
            alone.append(train(prep.d, p, sp.loss_set, sp.model, sp.train, sp.seed, P, aux,
                               show_progress=False))  # fmt: skip
        alone_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        together = train_together(specs, prep)
        together_s.append(time.perf_counter() - t0)
        with torch.no_grad():
            for r1, (r2, _) in zip(alone, together):
                diff = max(diff, float((r1.model(x) - r2.model(x)).abs().max()))
    out = {
        "benchmark": "ensemble_training",
        "controller": spec.loss_set.name,
        "n_dataset": len(prep.d),
        "seeds": a.seeds,
        "epochs": a.epochs,
        "one_by_one_s": min(alone_s),
        "ensemble_s": min(together_s),
        "speedup": min(alone_s) / min(together_s),
        "max_abs_output_diff": diff,
        "per_model_epoch_ms_one_by_one": 1e3 * min(alone_s) / (len(a.seeds) * a.epochs),
        "per_model_epoch_ms_ensemble": 1e3 * min(together_s) / (len(a.seeds) * a.epochs),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
