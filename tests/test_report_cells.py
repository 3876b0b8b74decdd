"""The report's cells (one Table I and its verdicts per value of a run tag) and its
dose-response, with its formal columns where the runs proved their controllers, on hand-made
run tables (and one MLflow store)."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from pimpcs.analysis import dose
from pimpcs.analysis.report import build_report, cell_key, write_report
from pimpcs.analysis.summaries import summarise
from tests.report_runs import P_RANDOM, outcome, paired_sweep


def test_cells_are_sorted_by_their_number():
    assert sorted(["n10", "n273", "n3"], key=cell_key) == ["n3", "n10", "n273"]
    ws = ["w4=1", "w4=0", "w4=10000", "w4=1e-3", "w4=0.1", "w4=100.0"]
    assert sorted(ws, key=cell_key) == ["w4=0", "w4=1e-3", "w4=0.1", "w4=1", "w4=100.0", "w4=10000"]


def test_one_table_and_verdicts_per_cell(tmp_path):
    df, outcomes = paired_sweep()
    plain = write_report(df, outcomes, {}, tmp_path / "plain")
    # runs without a cell tag: --by cell is the plain report
    same = write_report(df, outcomes, {}, tmp_path / "same", by="cell")
    assert same.markdown == plain.markdown and "## Cell" not in plain.markdown
    assert "cell" not in pd.read_csv(tmp_path / "same" / "table_I.csv").columns
    assert [f.name for f in same.files][-1] == "rates.png"
    # two cells: n10 (a copy of the sweep, its own runs) and n3
    other = df.assign(run_id=df.run_id + "b")
    outcomes |= {rid + "b": o for rid, o in outcomes.items()}
    cells = pd.concat([other.assign(cell="n10"), df.assign(cell="n3")], ignore_index=True)
    rep = write_report(cells, outcomes, {}, tmp_path / "cells", by="cell")
    md = rep.markdown
    assert md.index("## Cell `n3` (4 runs)") < md.index("## Cell `n10` (4 runs)")
    assert md.count("### The paper's conclusions") == 2 and md.count("## How the verdicts") == 1
    assert "### Scenarios" in md and "within each of the 2 cells (4 in all)" in md
    t = pd.read_csv(tmp_path / "cells" / "table_I.csv", dtype={"controller": str})
    assert list(t.columns[:2]) == ["cell", "controller"]
    assert list(zip(t.cell, t.controller)) == [("n3", "1"), ("n3", "2"), ("n10", "1"), ("n10", "2")]
    comp = pd.read_csv(tmp_path / "cells" / "comparisons.csv")
    assert list(comp.cell) == ["n3", "n3", "n10", "n10"] and list(comp.scope[:2]) == [
        "nominal",
        "all",
    ]
    # Holm within each cell (one Table I): 2 equal p-values per cell, each min(1, 2 p)
    assert comp.p_holm.tolist() == pytest.approx([min(1.0, 2 * P_RANDOM)] * 4)
    assert comp.p.tolist() == pytest.approx([P_RANDOM] * 4)
    assert comp.family.str.contains("of cell `n3`").tolist() == [True, True, False, False]
    assert {"rates_n3.png", "rates_n10.png"} <= {f.name for f in rep.files}
    assert all(f.exists() for f in rep.files)


def _dose_runs():
    """No. 3 with w4 off, 1 and 100 in two loss forms, 3 seeds each; one failed run."""
    rates = {  # (forms, weight) -> per-seed (success, safe)
        ("acting", "0"): [(0.5, 0.4), (0.7, 0.6), (0.6, 0.5)],
        ("acting", "1.0"): [(0.6, 0.8), (0.8, 0.8), (0.7, 0.8)],
        ("acting", "100.0"): [(0.2, 1.0), (0.4, 1.0), (0.6, 1.0)],
        ("paper", "0"): [(0.5, 0.4)],
        ("paper", "100.0"): [(0.1, 0.9), (0.3, 0.7), (0.2, 0.8)],
    }
    rows = [
        {"run_id": f"{forms}{w}{s}", "controller": "3", "seed": str(s), "status": "FINISHED",
         "success_rate": suc, "safe_rate": safe, "suite_success_rate": suc / 2,
         "suite_safe_rate": safe / 2, "cell": f"w4={w}", "dose_factor": "w4",
         "dose_weight": w, "loss_forms": forms}
        for (forms, w), per in rates.items()
        for s, (suc, safe) in enumerate(per)
    ]  # fmt: skip
    rows.append(rows[0] | {"run_id": "failed", "status": "FAILED", "success_rate": 0.0})
    return pd.DataFrame(rows)


def test_the_dose_is_chosen_on_the_validation_split_by_hand():
    """val/success_rate per seed; the weight with the best mean wins, ties go to the smaller
    weight, and a higher test figure elsewhere does not matter."""
    rows = []
    val = {("a", 0.0): [0.5, 0.5], ("a", 1.0): [0.7, 0.6], ("a", 100.0): [0.6, 0.7],
           ("b", 0.0): [0.4, 0.4], ("b", 10.0): [0.3, 0.5]}  # fmt: skip
    for (forms, w), vs in val.items():
        for seed, v in enumerate(vs):
            test = 0.9 if (forms, w) == ("a", 0.0) else 0.1  # the test's best is never chosen
            rates = {"success_rate": test, "safe_rate": 1.0, "suite_success_rate": test,
                     "suite_safe_rate": 1.0}  # fmt: skip
            rows.append({"run_id": f"{forms}{w}{seed}", "status": "FINISHED",
                         "controller": "3", "dose_factor": "w4", "dose_weight": str(w),
                         "loss_forms": forms, "val/success_rate": v, **rates})  # fmt: skip
    t = dose.dose_table(pd.DataFrame(rows))
    ch = dose.chosen_on_validation(t)
    assert list(zip(ch.loss_forms, ch.weight)) == [("a", 1.0), ("b", 0.0)]  # a: 0.65 tie
    assert ch.val_success_rate.tolist() == pytest.approx([0.65, 0.4])
    md = "\n".join(dose.section(t))
    assert "w4 = 1 for a forms" in md and "w4 = off for b forms" in md


def test_dose_response_table_by_hand(tmp_path):
    df = _dose_runs()
    t = dose.dose_table(df)
    assert list(zip(t.loss_forms, t.weight)) == [
        ("acting", 0.0), ("acting", 1.0), ("acting", 100.0), ("paper", 0.0), ("paper", 100.0)
    ]  # fmt: skip
    assert list(t.n_seeds) == [3, 3, 3, 1, 3]  # the failed run is left out
    t975 = 4.302653  # t_{0.975, 2}; sd 0.1 over 3 seeds: half-width t975 * 0.1 / sqrt 3
    row = t.iloc[0]  # acting, off: success 0.5, 0.7, 0.6; safe 0.4, 0.6, 0.5
    assert row.success_rate == pytest.approx(0.6) and row.safe_rate == pytest.approx(0.5)
    assert row.success_rate_ci95 == pytest.approx(t975 * 0.1 / math.sqrt(3), rel=1e-6)
    row = t.iloc[2]  # acting, 100: success 0.2, 0.4, 0.6 (sd 0.2); safe all 1 (sd 0)
    assert row.success_rate == pytest.approx(0.4)
    assert row.success_rate_ci95 == pytest.approx(t975 * 0.2 / math.sqrt(3), rel=1e-6)
    assert row.safe_rate == 1.0 and row.safe_rate_ci95 == 0.0
    assert row.suite_success_rate == pytest.approx(0.2)  # the suite's: 0.1, 0.2, 0.3
    assert row.suite_success_rate_ci95 == pytest.approx(t975 * 0.1 / math.sqrt(3), rel=1e-6)
    row = t.iloc[3]  # paper, off: one seed, no interval
    assert row.success_rate == 0.5 and math.isnan(row.success_rate_ci95)
    row = t.iloc[4]  # paper, 100: safe 0.9, 0.7, 0.8
    assert row.safe_rate == pytest.approx(0.8)
    assert row.safe_rate_ci95 == pytest.approx(t975 * 0.1 / math.sqrt(3), rel=1e-6)
    # the report writes it beside the cells' tables, with the figure
    rep = write_report(df, {}, {}, tmp_path, by="cell")
    csv = pd.read_csv(tmp_path / "dose_response.csv")
    assert csv.weight.tolist() == [0.0, 1.0, 100.0, 0.0, 100.0]
    assert csv.success_rate.tolist() == pytest.approx(t.success_rate.tolist())
    assert (tmp_path / "dose_response.png").stat().st_size > 5000
    assert {"dose_response.csv", "dose_response.png"} <= {f.name for f in rep.files}
    md = rep.markdown
    assert (
        "## Dose-response" in md
        and "| w4 | acting | 3 | 100 | 3 | 0.40 ± 0.50 | 1.00 ± 0.00 | 0.20 ± 0.25 | 0.50 ± 0.00 |"
        in md
    )
    assert "| w4 | paper | 3 | off | 1 | 0.50 ± n/a (1 seed) |" in md
    assert (
        md.index("## Cell `w4=0`") < md.index("## Cell `w4=1.0`") < md.index("## Cell `w4=100.0`")
    )
    # without the tags: no dose-response
    plain = write_report(df.drop(columns=["dose_weight"]), {}, {}, tmp_path / "plain")
    assert not {"dose_response.csv", "dose_response.png"} & {f.name for f in plain.files}


def test_report_from_mlflow_reads_the_cell_and_dose_tags(tmp_path):
    import mlflow

    uri = f"sqlite:///{tmp_path / 'm.db'}"
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("dose", artifact_location=str(tmp_path / "art"))
    parent = client.create_run(exp, tags={"sweep_id": "s1", "role": "sweep_parent"})
    for _, r in _dose_runs().iterrows():
        tags = {k: r[k] for k in ("controller", "seed", "cell", "dose_factor", "dose_weight")}
        run = client.create_run(exp, tags={"sweep_id": "s1", "loss_forms": r.loss_forms, **tags})
        for m in ("success_rate", "safe_rate"):
            client.log_metric(run.info.run_id, m, r[m])
        client.set_terminated(run.info.run_id, r.status)
    rep = build_report(uri, "dose", None, tmp_path / "out", by="cell")
    assert rep.markdown.startswith("# Table I regenerated (sweep s1, experiment dose)")
    t = pd.read_csv(tmp_path / "out" / "dose_response.csv")
    assert t.success_rate.tolist() == pytest.approx(
        dose.dose_table(_dose_runs()).success_rate.tolist()
    )
    runs = pd.read_csv(tmp_path / "out" / "runs.csv")
    assert {"cell", "dose_factor", "dose_weight", "loss_forms"} <= set(runs.columns)
    assert parent.info.run_id not in set(runs.run_id)


def test_dose_and_table_i_intervals_with_seeds_and_episodes_random(tmp_path):
    """Runs with per-episode outcomes: the dose points' and Table I's rate intervals are the
    seeds-and-episodes-random ones (inference.rate on the runs' tables); without: t over seeds."""
    from pimpcs.analysis.inference import rate

    df = _dose_runs()
    outcomes = {}
    for rid, r in zip(df.run_id, df.itertuples()):
        x = (np.arange(20) < round(20 * r.success_rate)).astype(int).tolist()
        outcomes[rid] = outcome("k", x, x)
    df = df.assign(success_rate=[np.mean(outcomes[r]["scenarios"]["nominal"]["success"])
                                 for r in df.run_id])  # fmt: skip
    t = dose.dose_table(df, outcomes)
    assert set(t.ci) == {dose.RANDOM}
    row = t.iloc[2]  # acting, 100: 3 seeds
    runs = df[(df.dose_weight == "100.0") & (df.loss_forms == "acting")].run_id
    tab = np.array([outcomes[r]["scenarios"]["nominal"]["success"] for r in runs])
    want = rate(tab)
    assert row.success_rate == pytest.approx(want.estimate)
    assert row.success_rate_ci95 == pytest.approx(stats.t.ppf(0.975, want.df) * want.se)
    assert "seeds and episodes random" in "\n".join(dose.section(t))
    # no outcomes: the t interval over seeds, said so
    t0 = dose.dose_table(df)
    assert set(t0.ci) == {dose.OVER_SEEDS} and "t over seeds" in "\n".join(dose.section(t0))
    # Table I
    s = summarise(df[df.cell == "w4=100.0"], "", outcomes)
    assert set(s.rate_ci) == {dose.RANDOM}
    rep = write_report(df, outcomes, {}, tmp_path, by="cell")
    assert "success and safe rates with seeds and episodes random" in rep.markdown


# ---- the formal columns (the run's verify stage) in the dose-response ----
FRAC, LEVEL = "verify/fraction_of_D", "verify/level"


def _half(x: list[float]) -> float:
    """The 95% t half-width over seeds, by its formula."""
    n = len(x)
    sd = math.sqrt(sum((v - sum(x) / n) ** 2 for v in x) / (n - 1))
    return stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)


# per weight, per seed: (proved share of D, proved level); None: a run without the stage
PROOFS = {
    "0": [(0.1, 0.0), (0.2, 1e-3), (0.3, 2e-3)],
    "1.0": [(0.4, 0.01), (0.6, 0.03), (0.8, 0.05)],
    "100.0": [(0.5, 0.02), None, (0.7, 0.04)],
}
VAL = {"0": 0.5, "1.0": 0.9, "100.0": 0.7}  # val/success_rate: 1.0 is chosen


def _proved_dose_runs(formal: bool = True) -> pd.DataFrame:
    rows = []
    for w, per in PROOFS.items():
        for s, proof in enumerate(per):
            r = {"run_id": f"{w}-{s}", "controller": "4", "seed": str(s), "status": "FINISHED",
                 "dose_factor": "w3", "dose_weight": w, "loss_forms": "acting",
                 "success_rate": 0.5, "safe_rate": 1.0, "suite_success_rate": 0.4,
                 "suite_safe_rate": 0.9, "val/success_rate": VAL[w]}  # fmt: skip
            if formal and proof is not None:
                r |= {FRAC: proof[0], LEVEL: proof[1]}
            rows.append(r)
    return pd.DataFrame(rows)


def test_the_dose_table_gains_the_proved_share_and_level_over_seeds(tmp_path):
    t = dose.dose_table(_proved_dose_runs())
    assert list(t.weight) == [0.0, 1.0, 100.0] and list(t.n_seeds) == [3, 3, 3]
    for (w, per), (_, row) in zip(PROOFS.items(), t.iterrows()):
        got = [p for p in per if p is not None]  # over the seeds that logged a proof
        for k, m in enumerate((FRAC, LEVEL)):
            x = [p[k] for p in got]
            assert row[m] == pytest.approx(sum(x) / len(x)), (w, m)
            assert row[m + "_ci95"] == pytest.approx(_half(x)), (w, m)
    # 100: two seeds, 0.5 and 0.7: sd 0.1 sqrt 2, half-width t_{0.975, 1} * 0.1
    assert t[FRAC + "_ci95"].iloc[2] == pytest.approx(stats.t.ppf(0.975, 1) * 0.1)
    md = "\n".join(dose.section(t))
    head = next(line for line in md.splitlines() if line.startswith("| factor"))
    assert "proved (share of D)" in head and "proved level" in head
    assert f"| 0.60 ± {_half([0.4, 0.6, 0.8]):.2f} | 0.03 ± {_half([0.01, 0.03, 0.05]):.3g} |" in md
    assert "t over seeds: one proof per run, so the seeds are the only random factor" in md
    # the weight chosen on validation (1.0) states its proved share beside its test figures
    assert f"proved (share of D) 0.60 ± {_half([0.4, 0.6, 0.8]):.2f}" in md
    # the report writes them into dose_response.csv, and the figure gains a third row
    write_report(_proved_dose_runs(), {}, {}, tmp_path / "with", by="cell")
    csv = pd.read_csv(tmp_path / "with" / "dose_response.csv")
    assert csv[FRAC].tolist() == pytest.approx([0.2, 0.6, 0.6])
    write_report(_proved_dose_runs(False), {}, {}, tmp_path / "without", by="cell")
    from matplotlib import image

    rows = {
        k: image.imread(tmp_path / k / "dose_response.png").shape[0] for k in ("with", "without")
    }
    assert rows == {"with": round(3 * 3.6 * 120), "without": round(2 * 3.6 * 120)}


def test_without_proofs_the_dose_table_is_unchanged():
    t = dose.dose_table(_proved_dose_runs(False))
    rates = [f"{m}{s}" for m in dose.RATES for s in ("", "_ci95")]
    assert list(t.columns) == [*dose.KEYS, "weight", "n_seeds", *rates, "val_success_rate", "ci"]
    assert "proved" not in "\n".join(dose.section(t))
