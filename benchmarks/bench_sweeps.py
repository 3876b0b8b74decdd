"""Wall time of whole sweeps through the command line (prints JSON).

    python benchmarks/bench_sweeps.py [--cache-dir DIR] [--ablation]

A tiny study (4 trials x 3 seeds x 10 epochs, full data and scenario suite) with
one job per seed and with each trial's seeds as one ensemble job (`hydra.sweeper.ensemble`),
one after the other in fresh directories sharing ``--cache-dir`` (fill it first with one
``python -m pimpcs`` run); with ``--ablation`` also ``+experiment=ablation -m`` (2 ensemble jobs:
No. 1-5 and No. 6-8 x 10 seeds, 200 epochs). Compare the figures of one run only: the machine
is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TINY = [
    "+sweep=tune", "-m", "hydra.sweeper.n_trials=4", "hydra.sweeper.seeds=[0,1,2]",
    "hydra.sweeper.search_space.epochs.low=10", "hydra.sweeper.search_space.epochs.high=10",
    "hydra.sweeper.study_name=tiny",
]  # fmt: skip


def timed(args: list[str], cwd: Path) -> dict:
    env = dict(os.environ, PIMPCS_PROGRESS="0", PYTHONWARNINGS="ignore")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pimpcs", *args], cwd=cwd, env=env,
                       capture_output=True, text=True)  # fmt: skip
    out = {"rc": r.returncode, "wall_s": round(time.perf_counter() - t0, 1)}
    if r.returncode:
        out["stderr"] = r.stderr[-2000:]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache-dir", default=".cache/pimpcs")
    ap.add_argument("--ablation", action="store_true")
    a = ap.parse_args()
    cache = f"cache_dir={Path(a.cache_dir).resolve()}"
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for ens in ("false", "true"):
            d = Path(tmp) / f"tiny_{ens}"
            d.mkdir()
            res[f"tiny_study_ensemble_{ens}"] = timed(
                [*TINY, f"hydra.sweeper.ensemble={ens}", cache], d
            )
        if a.ablation:
            d = Path(tmp) / "ablation"
            d.mkdir()
            res["ablation"] = timed(["+experiment=ablation", "-m", cache], d)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
