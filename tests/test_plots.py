"""Plots that stand alone (issue 44): each names what it shows (scenario, split), keeps its
legend off the data, labels its axes with units, and counts epochs in whole numbers. The
figures are caught as they are closed and read back (no image comparison)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest


@pytest.fixture
def figures(monkeypatch):
    """The figures the code under test closes, kept open for reading."""
    caught = []
    monkeypatch.setattr(plt, "close", lambda fig=None: caught.append(fig))
    yield caught
    monkeypatch.undo()
    plt.close("all")


def _outside(fig, ax) -> bool:
    """The axes' legend lies outside the axes' data area."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    leg = ax.get_legend().get_window_extent(r)
    return not leg.overlaps(ax.get_window_extent(r))


def _title(fig, ax) -> str:
    return " ".join(x for x in (ax.get_title(), fig._suptitle.get_text() if fig._suptitle else ""))


def test_rates_plot_names_scenario_split_and_keeps_its_legend_outside(tmp_path, figures):
    from pimpcs.analysis.report import plot_rates

    t = pd.DataFrame({"controller": ["1", "7"], "success_rate": [0.8, 1.0],
                      "success_rate_ci95": [0.1, 0.0], "safe_rate": [0.9, 0.6],
                      "safe_rate_ci95": [0.05, 0.1], "paper_success_rate": [0.76, 1.0],
                      "paper_safe_rate": [0.9, 0.61]})  # fmt: skip
    plot_rates(t, tmp_path / "rates.png", cell="n5")
    (fig,) = figures
    ax = fig.axes[0]
    title = _title(fig, ax)
    assert "nominal scenario" in title and "test split" in title and "n5" in title
    assert "fraction of episodes" in ax.get_ylabel()
    assert [x.get_text() for x in ax.get_xticklabels()] == ["no1", "no7"]  # one name
    assert _outside(fig, ax)


def test_diagnostics_plot_integer_epochs_legend_outside_zero_norms_marked(tmp_path, figures):
    from pimpcs.learn.diagnostics import plot_shares

    hist = [
        {"epoch": e, "L1/grad_share": 0.6, "L1/grad_norm": 1.0 / (e + 1), "L3~/grad_share": 0.4,
         "L3~/grad_norm": 0.0 if e == 2 else 0.5, "L3~/active": 0.3}
        for e in range(5)
    ]  # fmt: skip
    plot_shares(hist, tmp_path / "d.png", "no7-seed0")
    (fig,) = figures
    fig.canvas.draw()
    for ax in fig.axes:
        ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
        assert all(float(t).is_integer() for t in ticks), ticks
        assert _outside(fig, ax)
        labels = ax.get_legend_handles_labels()[1]
        assert "L3_aux" in " ".join(labels) and "L3~" not in " ".join(labels)  # one name
    assert "1e-30" not in fig.axes[1].get_ylabel()
    assert "exactly 0" in " ".join(fig.axes[1].get_legend_handles_labels()[1])
    assert "training data" in fig._suptitle.get_text()


def test_default_diagnostics_give_a_trend_over_the_default_epochs():
    # the default run's 200 epochs: enough diagnostic points to read a trend (>= 20, the first
    # and the last epoch among them), at whole epochs
    from pimpcs.learn.train import TrainSettings, _diagnose_now

    st = TrainSettings(epochs=200)
    at = [e for e in range(st.epochs) if _diagnose_now(st, e)]
    assert len(at) >= 20 and at[0] == 0 and at[-1] == 199


def test_pareto_plot_axis_titles_and_labels_off_the_markers(tmp_path, figures):
    import optuna

    from pimpcs.plugins.tuning.results import study_description, write_front

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(directions=["maximize", "maximize"], study_name="s")
    for v in [(0.5, 0.9), (0.9, 0.5), (0.4, 0.4)]:
        t = study.ask({"lr": optuna.distributions.FloatDistribution(1e-3, 1e-1)})
        study.tell(t, list(v))
    objs = ["val/success_rate", "val/safe_rate"]
    write_front(study, objs, tmp_path)
    (fig,) = figures
    ax = fig.axes[0]
    assert "validation split" in ax.get_xlabel() and "fraction of episodes" in ax.get_ylabel()
    assert "validation" in ax.get_title()
    assert _outside(fig, ax)
    for a in ax.texts:  # each trial's label set off its marker
        assert a.get_text().startswith("trial ") and tuple(a.xyann) != (0, 0)
    note = study_description(
        study, objs, ["maximize", "maximize"], "python -m pimpcs -m x", "1", "r"
    )
    assert note.index("Objectives") < note.index("## Best trials") < note.index("## Pareto front")
    assert "python -m pimpcs -m x" in note and "#/experiments/1/runs/r/artifacts/study/" in note
    assert len(note) <= 8000


def test_case_plot_units_and_what_it_shows(tmp_path, figures):
    from types import SimpleNamespace

    from pimpcs.evaluation.evaluate import plot_case
    from pimpcs.systems.planar_quadrotor import PlanarQuadrotor

    sysm = PlanarQuadrotor()
    n = 20
    states = np.zeros((1, n, sysm.nx))
    sur = SimpleNamespace(states=states, t=np.arange(n) * 0.1)
    ref = SimpleNamespace(states=states, s0=np.zeros((1, sysm.nx)))
    plot_case(sur, ref, 0, tmp_path / "c.png", sysm)
    (fig,) = figures
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert all("[" in lab and "]" in lab for lab in labels), labels  # units
    assert "test case 1" in fig._suptitle.get_text()
