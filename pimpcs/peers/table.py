"""``python -m pimpcs.peers.table --uri URI --study TAG``: the side-by-side table of
docs/results_peers.md from the FINISHED MLflow runs tagged ``study=TAG`` (pimpcs's runs and the
peers'), with the MPC and the LQR from the benchmark those runs share.

Two tables: per scenario, each controller's success / safe rate on the test split with the exact
(Clopper-Pearson) lower bounds; per controller, what it cost (training wall time, expert solves,
parameters) and its latency per step. Every number is read from the runs; none is computed here
but means over the suite.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from pimpcs.tracking.store import ForeignStore, check_store

LABELS = {
    "do_mpc": "do-mpc",
    "do_mpc_on_d": "do-mpc on D",
    "neuromancer": "NeuroMANCER DPC",
    "robust": "pimpcs robust",  # the robust recipe (+experiment=robust: No. 8 + DAgger)
}
ORDER = ("7", "1", "robust", "do_mpc_on_d", "do_mpc", "neuromancer")


def _key(r: Any) -> str:
    """A run's column: its ``recipe`` tag (``robust``: conf/experiment/robust.yaml), else its
    ``controller`` tag (``7``, ``do_mpc``, ...)."""
    return r.data.tags.get("recipe") or r.data.tags.get("controller", "?")


def _label(controller: str) -> str:
    if controller.isdigit():
        return f"pimpcs no{controller}"
    return LABELS.get(controller, controller)


def study_runs(uri: str, study: str, experiment: str = "pimpcs") -> list[Any]:
    """Every FINISHED run tagged ``study``, newest first (ValueError: no such experiment)."""
    # mlflow is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise ValueError(f"--uri {uri}: no experiment {experiment!r} in this store")
    return client.search_runs(
        [exp.experiment_id],
        f"tags.study = '{study}' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=5000,
    )


def runs(uri: str, study: str, experiment: str = "pimpcs") -> list[Any]:
    """The study's FINISHED runs, the newest per column (:func:`_key`), in :data:`ORDER` (others
    after)."""
    found = study_runs(uri, study, experiment)
    newest: dict[str, Any] = {}
    for r in found:
        newest.setdefault(_key(r), r)
    if not newest:
        raise ValueError(f"--study {study}: no FINISHED run tagged study={study} in {uri}")
    rank = {c: i for i, c in enumerate(ORDER)}
    return [newest[c] for c in sorted(newest, key=lambda c: (rank.get(c, len(ORDER)), c))]


def _benchmark(uri: str, run_id: str) -> dict:
    import mlflow

    with tempfile.TemporaryDirectory() as tmp:
        path = mlflow.artifacts.download_artifacts(
            run_id=run_id, artifact_path="benchmark.json", dst_path=tmp, tracking_uri=uri
        )
        return json.loads(Path(path).read_text())


def _rate(m: dict[str, Any], scenario: str) -> str:
    def get(k: str) -> float:
        v = m.get(f"{scenario}/{k}", m.get(k))
        return float("nan") if v is None else float(v)

    s, f, ls, lf = (get(k) for k in ("success_rate", "safe_rate", "success_lcb", "safe_lcb"))
    if math.isnan(s):
        return "n/a"
    return f"{s:.2f} / {f:.2f} (≥ {ls:.2f} / {lf:.2f})"


def _num(v: Any, fmt: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return format(float(v), fmt)


def _get(m: dict[str, float], *names: str) -> float | None:
    """The first of ``names`` a run logged (pimpcs's metric names, before and after the
    prefixed ones: ``n_parameters`` / ``model/n_parameters``, ...)."""
    return next((m[k] for k in names if k in m), None)


def table(uri: str, study: str, experiment: str = "pimpcs") -> str:
    rs = runs(uri, study, experiment)
    bench = _benchmark(uri, rs[0].info.run_id)
    scenarios = list(bench["scenarios"])
    base = bench["baselines"]
    for r in rs[1:]:  # the MPC and LQR columns hold for every run only on the same episodes
        other = _benchmark(uri, r.info.run_id)["baselines"]
        for b in ("mpc", "lqr"):
            for sc in scenarios:
                if other.get(b, {}).get(sc, {}).get("success_rate") != base[b][sc]["success_rate"]:
                    raise ValueError(
                        f"run {r.info.run_id} ({r.data.tags.get('controller')}) was measured on "
                        f"other episodes than run {rs[0].info.run_id}: its {b} on {sc} differs"
                    )
    names = [_label(_key(r)) for r in rs]
    n = int(bench["scenarios"][scenarios[0]].get("n_episodes", 0))
    lines = [
        f"Success / safe rate on the test split ({n} episodes per scenario), with the exact "
        f"lower bounds at confidence {1 - float(bench.get('delta', 0.05)):.2f} in brackets:",
        "",
        "| scenario | " + " | ".join([*names, "MPC", "LQR"]) + " |",
        "|---|" + "---|" * (len(names) + 2),
    ]
    for sc in scenarios:
        cells = [_rate(r.data.metrics, sc) for r in rs]
        cells += [_rate(base[b][sc], "") for b in ("mpc", "lqr")]
        lines.append(f"| {sc} | " + " | ".join(cells) + " |")
    suite = [
        f"{_num(_get(r.data.metrics, 'suite_success_rate', 'all/success_rate'), '.2f')} / "
        f"{_num(_get(r.data.metrics, 'suite_safe_rate', 'all/safe_rate'), '.2f')}"
        for r in rs
    ]
    for b in ("mpc", "lqr"):
        ok = [base[b][sc]["success_rate"] for sc in scenarios]
        sf = [base[b][sc]["safe_rate"] for sc in scenarios]
        suite.append(f"{sum(ok) / len(ok):.2f} / {sum(sf) / len(sf):.2f}")
    lines.append("| **suite mean** | " + " | ".join(suite) + " |")
    lines += [
        "",
        "What each cost and how fast it runs (training wall: the training alone; the expert's "
        "solves are counted separately, with their wall time where the run made them):",
        "",
        "| controller | training wall [s] | expert solves | sampling wall [s] | parameters | "
        "step, closed loop [ms] | TorchScript call [µs] |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in zip(names, rs):
        m = r.data.metrics
        solves = _get(m, "peer/expert_solves", "expert_solves", "data/n_tuples", "n_dataset")
        lines.append(
            f"| {name} | {_num(_get(m, 'train_wall_s', 'train/wall_s'), '.1f')} | "
            f"{_num(solves, ',.0f')} | "
            f"{_num(_get(m, 'peer/sample_wall_s', 'sample_wall_s'), '.1f')} | "
            f"{_num(_get(m, 'n_parameters', 'model/n_parameters'), ',.0f')} | "
            f"{_num(_get(m, 'timing/surrogate_step_ms', 'surrogate_step_ms'), '.3f')} | "
            f"{_num(m.get('latency/torchscript_us'), '.1f')} |"
        )
    mpc_ms = _get(rs[0].data.metrics, "timing/mpc_step_ms", "mpc_step_ms")
    lines.append(f"| MPC | n/a | one per step | n/a | n/a | {_num(mpc_ms, '.3f')} | n/a |")
    lines += ["", "Runs: " + ", ".join(f"{nm} `{r.info.run_id}`" for nm, r in zip(names, rs))]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pimpcs.peers.table", description=__doc__)
    ap.add_argument("--uri", required=True, help="the MLflow store, e.g. sqlite:////abs/mlflow.db")
    ap.add_argument("--study", required=True, help="the study tag the runs carry (study=...)")
    ap.add_argument("--experiment", default="pimpcs")
    a = ap.parse_args(argv)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    try:
        check_store(a.uri, key="--uri", must_exist=True)
        print(table(a.uri, a.study, a.experiment))
    except (ForeignStore, ValueError) as e:
        print(f"pimpcs.peers.table: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from pimpcs.util.heap import skip_final_collection

    skip_final_collection()
    sys.exit(main())
