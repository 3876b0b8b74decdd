"""The run's verify stage (pimpcs.runs.proof) and Table I's formal column: hand-made proofs and
states, and one tiny tracked run with the stage on."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from pimpcs.runs.proof import metrics
from tests.cli import TINY, mlflow_runs, run_cli


def _summary(level: float = 1.0) -> dict:
    return {
        "level": level,
        "inner_level": 0.01,
        "alpha": 1e-3,
        "boxes": 10,
        "wall_s": 2.0,
        "P": [[1.0, 0.0], [0.0, 4.0]],
        "center": [0.5, 0.0],
    }


def test_the_proved_set_measured_against_d_and_the_landings():
    # V(s) = (s - c)' diag(1, 4) (s - c) <= 1, c = (0.5, 0)
    d = np.array([[0.5, 0.0], [1.6, 0.0], [0.5, 0.6], [1.4, 0.2]])  # V: 0, 1.21, 1.44, 0.97
    visited = {
        "nominal": np.array(
            [
                [[3.0, 0.0], [1.4, 0.0], [0.6, 0.0]],  # enters at its second state
                [[3.0, 1.0], [2.0, 1.0], [np.nan, np.nan]],  # never (and diverges)
            ]
        )
    }
    m = metrics(_summary(), d, visited)
    assert m["verify/fraction_of_D"] == pytest.approx(2 / 4)
    assert m["verify/nominal/fraction_visited"] == pytest.approx(2 / 6)
    assert m["verify/nominal/episodes_entering"] == pytest.approx(1 / 2)
    assert m["verify/proved"] == 1.0 and m["verify/level"] == 1.0
    assert metrics(_summary(0.0), d, visited)["verify/proved"] == 0.0


def test_table_i_shows_the_proved_share_where_runs_have_it():
    from pimpcs.analysis.markdown_tables import markdown_table
    from pimpcs.analysis.summaries import summarise

    frac = {"2": [0.1, 0.3, 0.2], "4": [0.5, 0.7, 0.6]}
    rows = [
        {
            "controller": c,
            "status": "FINISHED",
            "seed": str(i),
            "success_rate": 1.0,
            "safe_rate": 1.0,
            "landing_time": 6.0,
            "tracking_error": 0.01,
            "verify/fraction_of_D": f,
            "verify/proved": 1.0,
        }  # fmt: skip
        for c, fs in frac.items()
        for i, f in enumerate(fs)
    ]
    t = summarise(pd.DataFrame(rows))
    md = markdown_table(t, paper=False)
    assert "Proved (D)" in md.splitlines()[0]
    half = stats.t.ppf(0.975, 2) * np.std([0.5, 0.7, 0.6], ddof=1) / np.sqrt(3)
    assert f"0.60 ± {half:.2f}" in md
    without = pd.DataFrame(rows).drop(columns=["verify/fraction_of_D", "verify/proved"])
    plain = markdown_table(summarise(without), False)
    assert "Proved" not in plain


@pytest.mark.slow
def test_a_tracked_run_with_the_verify_stage(tmp_path, tiny_cache):
    args = [*TINY, tiny_cache, "verify.enabled=true", "verify.time_limit=5", "verify.P=fit"]
    p = run_cli(args, tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    client, (r,) = mlflow_runs(tmp_path / "mlflow.db")
    m = r.data.metrics
    for k in ("level", "inner_level", "alpha", "boxes", "wall_s", "proved", "fraction_of_D"):
        assert f"verify/{k}" in m, k
    assert 0 <= m["verify/fraction_of_D"] <= 1 and m["verify/wall_s"] > 0
    assert "verify/nominal/fraction_visited" in m and "verify/nominal/episodes_entering" in m
    arts = {a.path for a in client.list_artifacts(r.info.run_id, "verify")}
    assert "verify/verify.json" in arts
    local = client.download_artifacts(r.info.run_id, "verify/verify.json", str(tmp_path))
    with open(local) as fh:
        summary = json.load(fh)
    assert summary["level"] == m["verify/level"] and summary["P_used"] == "fit"


def test_a_loop_without_a_fitted_p_is_proved_with_the_runs(tmp_path, monkeypatch):
    """``verify.P`` both or fit on a loop whose linearisation has spectral radius >= 1 (no
    fitted P): the stage proves with the run's P and says why, so the run keeps its proof (level
    0 where nothing is proved) instead of failing after training; ``P=run`` is unchanged."""
    from types import SimpleNamespace

    import pimpcs.verification as verification
    from pimpcs.runs.proof import prove
    from pimpcs.verification.region import UnstableLoop

    why = "the linearised closed loop has spectral radius 1 >= 1: no P"
    calls = []

    def fake(ctrl, base, which, **kw):
        calls.append(which)
        if which != "run":
            raise UnstableLoop(why)
        return _summary(0.0) | {"P_used": "run"}

    monkeypatch.setattr(verification, "verify_controller_dir", fake)
    for which in ("both", "fit"):
        calls.clear()
        settings = SimpleNamespace(P=which, alpha=1e-3, time_limit=5.0, max_boxes=10, float32=True)
        s = prove(tmp_path / "ctrl", tmp_path / which, settings, 0)
        assert calls == [which, "run"] and s["P_used"] == "run" and s["fit_refused"] == why
        assert json.loads((tmp_path / which / "verify.json").read_text())["fit_refused"] == why
        assert metrics(s, np.zeros((3, 2)), {})["verify/proved"] == 0.0
    calls.clear()
    s = prove(
        tmp_path / "ctrl", tmp_path / "run", SimpleNamespace(**{**vars(settings), "P": "run"}), 0
    )
    assert calls == ["run"] and "fit_refused" not in s
    assert issubclass(UnstableLoop, ValueError)  # callers catching ValueError still do
