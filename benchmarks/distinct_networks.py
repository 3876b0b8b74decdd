"""Do the controllers of a sweep train different networks? (prints JSON)

    python benchmarks/distinct_networks.py [--tracking-uri URI] [--experiment ablation]
                                           [--sweep-id ID]

For each seed, every pair of Table I controllers is compared on the final value of L1 on the
fixed diagnostic batch (``diag/L1/value``: the same rows of D for every run of a seed) and on
the last epoch's mean L1 over the training batches (``train/L1``: the same batch order for a
seed). Two runs that trained the same network give the same numbers to the last digit; the
paper's forms, where L4 has exactly zero gradient on ``y >= 0``, give such pairs (No. 3 = 4).
Prints, per pair, the number of seeds with identical values and the smallest relative
difference over seeds.
"""

from __future__ import annotations

import argparse
import itertools
import json


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracking-uri", default="sqlite:///mlflow.db")
    ap.add_argument("--experiment", default="ablation")
    ap.add_argument("--sweep-id", default=None)
    a = ap.parse_args(argv)
    import mlflow

    client = mlflow.MlflowClient(a.tracking_uri)
    exp = client.get_experiment_by_name(a.experiment)
    if exp is None:
        raise SystemExit(f"no experiment {a.experiment!r} in {a.tracking_uri}")
    runs = client.search_runs([exp.experiment_id], "tags.controller != ''", max_results=5000)
    sweeps = sorted({r.data.tags.get("sweep_id") for r in runs if r.data.tags.get("sweep_id")})
    sweep = a.sweep_id or (sweeps[-1] if sweeps else None)
    runs = [r for r in runs if r.data.tags.get("sweep_id") == sweep and r.info.status == "FINISHED"]
    by: dict[tuple[str, str], dict[str, float]] = {}
    for r in runs:
        key = (r.data.tags["controller"], r.data.tags.get("seed", "?"))
        by[key] = {k: r.data.metrics.get(k) for k in ("diag/L1/value", "train/L1")}
    ctrls = sorted({c for c, _ in by}, key=lambda c: (not c.isdigit(), c.zfill(3)))
    seeds = sorted({s for _, s in by})
    out = {"experiment": a.experiment, "sweep_id": sweep, "runs": len(runs), "pairs": {}}
    for c1, c2 in itertools.combinations(ctrls, 2):
        rec = {}
        for m in ("diag/L1/value", "train/L1"):
            same, rel = 0, []
            for s in seeds:
                v1, v2 = by.get((c1, s), {}).get(m), by.get((c2, s), {}).get(m)
                if v1 is None or v2 is None:
                    continue
                same += v1 == v2
                rel.append(abs(v1 - v2) / max(abs(v1), abs(v2), 1e-300))
            rec[m] = {"seeds": len(rel), "identical": same, "min_rel_diff": min(rel, default=None)}
        out["pairs"][f"No.{c1} vs No.{c2}"] = rec
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
