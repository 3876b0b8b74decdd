"""The results page's held-out table (pimpcs.analysis.held_out) on hand-made runs: counts
pooled per training set, labels from the trained_on tags, the left-out families named."""

from __future__ import annotations

import pandas as pd

from pimpcs.analysis.held_out import held_out_rows, held_out_section, left_out


def _oc(**scen):
    return {"format": 1, "split": "test", "scenarios": {
        sc: {"n": len(s), "success": s, "safe": f} for sc, (s, f) in scen.items()}}  # fmt: skip


def test_held_out_table_on_hand_made_runs() -> None:
    no_wind = "nominal,mismatch,noise,rotor_fault,lag,low_fast,ood"
    no_rotor = "nominal,wind,mismatch,noise,lag,low_fast,ood"
    ok = pd.DataFrame({"run_id": ["a", "b", "c"], "trained_on": [no_wind, no_wind, no_rotor]})
    outcomes = {
        "a": _oc(wind=([1, 0, 0, 0], [1, 1, 0, 0]), gust=([1, 1], [1, 1])),
        "b": _oc(wind=([1, 1, 0, 0], [1, 1, 1, 0]), gust=([0, 1], [1, 1])),
        "c": _oc(wind=([1, 1, 1, 1], [1, 1, 1, 1]), rotor_fault=([0, 0, 1], [0, 1, 1])),
    }
    rows = {(r["trained_on"], r["scenario"]): r for r in held_out_rows(ok, outcomes)}
    w = rows[(no_wind, "wind")]
    assert (w["n"], w["success"], w["safe"], w["runs"]) == (8, 3, 5, 2)  # pooled over a, b
    assert w["label"] == "held-out" and rows[(no_wind, "gust")]["label"] == "held-out"
    assert rows[(no_rotor, "wind")]["label"] == "in-distribution"
    assert rows[(no_rotor, "rotor_fault")]["label"] == "held-out"
    lo, hi = w["success_ci"]
    assert lo < 3 / 8 < hi and lo > 0 and hi < 1
    assert left_out(tuple(no_wind.split(","))) == "wind"
    assert left_out(tuple(no_rotor.split(","))) == "rotor"
    md = "\n".join(held_out_section(ok, outcomes))
    # Clopper-Pearson (scipy, exact): 3 of 8 [0.085, 0.755]; 4 of 4 [0.398, 1]
    assert "| wind (2) | **0.38 / 0.62** (held-out) [0.09, 0.76] | **0.75 / 1.00** (held-out)" in md
    assert "| rotor (1) | 1.00 / 1.00 (in-distribution) [0.40, 1.00] |  | **0.33 / 0.67**" in md


def test_one_training_set_gives_no_table() -> None:
    ok = pd.DataFrame({"run_id": ["a"], "trained_on": ["nominal"]})
    assert held_out_section(ok, {"a": _oc(wind=([1], [1]))}) == []


def test_results_pages_refuses_to_write_over_its_store(tmp_path) -> None:
    """scripts/results_pages.py: --out or --reports naming the store it reads exits 2 and the
    store keeps its bytes (checked before anything is read or written)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "scripts" / "results_pages.py"
    spec = importlib.util.spec_from_file_location("results_pages", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    db = tmp_path / "mlflow.db"
    db.write_bytes(b"not touched")
    uri = f"sqlite:///{db}"
    assert mod.main(["--tracking-uri", uri, "--out", str(db)]) == 2
    assert (
        mod.main(
            ["--tracking-uri", uri, "--out", str(tmp_path / "p.md"), "--reports", str(tmp_path)]
        )
        == 2
    )
    assert db.read_bytes() == b"not touched"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mlflow.db"]
