"""The disturbance estimates the offset-free expert meets on the validation split.

    python benchmarks/disturbance_range.py [--experiment harder] [--episodes 10] [overrides...]

Runs the offset-free expert (``expert=offset_free``, its observer and target) on the first
``--episodes`` validation episodes of each scenario of ``+experiment=<experiment>`` (default
``harder``) and prints, per scenario and over the suite, the largest and the 99th-percentile
``|d_hat_i|`` of every disturbance component along the episodes, and the suite's maxima scaled
by 1.25: the ``learner.disturbance_bound`` a surrogate that carries the estimate should be
trained on (D's disturbances must cover what the observer reports). Validation split only:
the bound is a setting, chosen where no reported figure comes from.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", default="harder")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args(argv)
    from pimpcs.config import build_spec
    from pimpcs.expert import NMPC
    from pimpcs.simulation.simulate import simulate

    with initialize_config_dir(str(ROOT / "conf")):
        cfg = compose("config", [f"+experiment={a.experiment}", "expert=offset_free", *a.overrides])
    spec = build_spec(cfg)
    f = spec.foundation
    system, expert = f.system, f.expert
    names = [system.state_names[i] for i in system.velocity_states]
    splits = spec.eval.draw(system, f.sim, np.zeros((1, system.nx)))
    out: dict = {"experiment": a.experiment, "split": "val", "components": names}
    per: dict = {}
    suite = []
    for case in splits["val"]:
        if case.real.delay.any():  # the delay scenario needs the predictor, not a bound
            continue
        k = min(a.episodes, len(case.s0))
        d_all = []
        for i in range(k):
            mpc = NMPC(system, expert)
            d_hat = []

            def policy(y, mpc=mpc, d_hat=d_hat):
                u = mpc(y)
                d_hat.append(mpc.estimator.d_hat.copy())
                return u

            simulate(policy, case.s0[i : i + 1], system, f.sim, case.real.take(np.arange(i, i + 1)))
            d_all.append(np.abs(np.array(d_hat)))
        d = np.concatenate(d_all)
        suite.append(d)
        per[case.name] = {
            "max": np.round(d.max(0), 3).tolist(),
            "p99": np.round(np.percentile(d, 99, axis=0), 3).tolist(),
        }
    d = np.concatenate(suite)
    out["scenarios"] = per
    out["suite_max"] = np.round(d.max(0), 3).tolist()
    out["suggested_bound"] = np.round(1.25 * d.max(0), 2).tolist()
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
