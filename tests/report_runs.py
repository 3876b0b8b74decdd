"""Hand-made runs and their per-episode outcomes for the report's tests
(tests/test_report.py, tests/test_report_cells.py, tests/test_peers.py): no MLflow."""

import numpy as np
import pandas as pd


def outcome(key, success, safe):
    return {
        "format": 1,
        "split": "test",
        "scenarios": {
            "nominal": {"key": key, "n": len(success), "success": success, "safe": safe},
            "wind": {"key": key + "w", "n": len(success), "success": safe, "safe": safe},
        },
    }


def paired_sweep(keys=("k", "k")):
    """No. 1 and 2 over 2 seeds on the same 10 episodes; No. 2 lands 4 more and loses 1 in
    seed 0, lands 2 more and loses 1 in seed 1 (n10 = 6, n01 = 2 over the seeds; per-seed
    differences 0.3 and 0.1), equal safe outcomes."""
    b = [1, 1, 1, 1, 1, 0, 0, 0, 0, 0]
    a = {"0": [0, 1, 1, 1, 1, 1, 1, 1, 1, 0], "1": [0, 1, 1, 1, 1, 1, 1, 0, 0, 0]}
    rows, outcomes = [], {}
    for seed in ("0", "1"):
        for c, x, key in (("1", b, keys[0]), ("2", a[seed], keys[1])):
            rid = f"r{c}{seed}"
            rows.append(
                {
                    "run_id": rid,
                    "controller": c,
                    "seed": seed,
                    "status": "FINISHED",
                    "success_rate": np.mean(x),
                    "safe_rate": 1.0,
                    "suite_success_rate": np.mean(x) / 2 + 0.5,
                    "tracking_error": 0.1 if c == "1" else 0.05 + 0.01 * int(seed),
                }
            )
            outcomes[rid] = outcome(key, x, [1] * 10)
    return pd.DataFrame(rows), outcomes


# seeds and episodes random on paired_sweep's outcomes (2 seeds x 10 episodes): the two-way
# mean squares of the differences D (seed, episode) are MS_seed = 10 * var(0.3, 0.1) = 0.2,
# MS_episode = 2 * var(episode means -1, 0, 0, 0, 0, 1, 1, .5, .5, 0) = 0.68889 and
# MS_res = 0.8 / 9; Var = (max(0, MS_s - MS_r) + max(0, MS_e - MS_r) + MS_r) / 20 = 0.04:
# se 0.2, t = 0.2 / 0.2 = 1 on min(2, 10) - 1 = 1 dof (Cauchy): p = 0.5
P_RANDOM = 0.5
SE_RANDOM = 0.2
