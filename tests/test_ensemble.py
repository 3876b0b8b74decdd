"""Stacked-ensemble training of several seeds (``train_ensemble``) against training each alone."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from pimpcs.learn.losses import LossSet
from pimpcs.learn.lyapunov import LyapunovSettings, fit_P
from pimpcs.learn.model import ModelSettings
from pimpcs.learn.train import TrainSettings, train, train_ensemble
from tests.cli import TINY, mlflow_runs, run_cli
from tests.test_train_schedule import P, _data

MS = ModelSettings(hidden=8, depth=2, activation="sigmoid")


@pytest.mark.parametrize("kernel", ["compiled", "torch"])
@pytest.mark.parametrize(
    "terms", [("L1",), ("L1", "L2"), ("L1", "L2", "L3~", "L4~")], ids=["l1", "l1_l2", "full"]
)
def test_each_member_follows_its_own_training(terms, kernel) -> None:
    """Same seeds -> the same weights, loss histories and outputs as separate runs of ``train``
    (float32 tolerance: torch's batched kernels round differently; the compiled step computes
    each member alone, so there they are equal)."""
    d = _data(n_traj=12, T=25)
    ls = LossSet(name="x", terms=terms, w2=10.0, w3=1.0, w4=10.0)
    ts = TrainSettings(epochs=15, batch_size=64, lr=3e-3, threads=1, kernel=kernel)
    fit = fit_P(d.s, d.s_plus, LyapunovSettings()) if ls.needs_P else None
    Pm = None if fit is None else fit.P
    seeds = [0, 1, 5]
    rng = np.random.default_rng(9)
    aux = [rng.uniform(-0.5, 0.5, (90, 6)) for _ in seeds] if ls.uses_aux else None
    together = train_ensemble(d, P, ls, MS, ts, seeds, Pm, aux, show_progress=False)
    x = torch.as_tensor(np.random.default_rng(3).normal(size=(200, 6)) * 0.3, dtype=torch.float32)
    outs = []
    for i, seed in enumerate(seeds):
        alone = train(d, P, ls, MS, ts, seed, Pm, None if aux is None else aux[i],
                      show_progress=False)  # fmt: skip
        assert together[i].epochs == alone.epochs == 15
        for a, b in zip(together[i].history, alone.history):
            assert a.keys() == b.keys()
            for k in a:
                assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-7), (seed, k)
        with torch.no_grad():
            ua, ub = together[i].model(x).numpy(), alone.model(x).numpy()
        np.testing.assert_allclose(ua, ub, atol=1e-5, rtol=1e-4)
        outs.append(ua)
    # and the members are different networks (not one model copied)
    assert np.abs(outs[0] - outs[1]).max() > 1e-3


@pytest.mark.parametrize("kernel", ["compiled", "torch"])
def test_members_with_different_loss_sets_follow_their_own_training(kernel) -> None:
    """The ablation's case: controllers with different loss sets (with and without the
    auxiliary set, L3 beside L3~) in one ensemble; each member as ``train`` alone."""
    d = _data(n_traj=12, T=25)
    fit = fit_P(d.s, d.s_plus, LyapunovSettings())
    rng = np.random.default_rng(9)
    members = [  # (terms, seed, with aux)
        (("L1",), 0, False),
        (("L1", "L2", "L3", "L4"), 0, False),
        (("L1", "L2", "L3~", "L4~"), 0, True),
        (("L1", "L3~"), 2, True),
    ]
    lss = [LossSet(name="+".join(t), terms=t, w2=10.0, w3=1.0, w4=10.0) for t, _, _ in members]
    auxs = [rng.uniform(-0.5, 0.5, (90, 6)) if a else None for _, _, a in members]
    seeds = [sd for _, sd, _ in members]
    ts = TrainSettings(epochs=12, batch_size=64, lr=3e-3, threads=1, kernel=kernel)
    together = train_ensemble(d, P, lss, MS, ts, seeds, fit.P, auxs, show_progress=False)
    x = torch.as_tensor(np.random.default_rng(3).normal(size=(200, 6)) * 0.3, dtype=torch.float32)
    for i, (ls, seed, a) in enumerate(zip(lss, seeds, auxs)):
        alone = train(d, P, ls, MS, ts, seed, fit.P, a, show_progress=False)
        for ha, hb in zip(together[i].history, alone.history):
            assert ha.keys() == hb.keys()
            for k in ha:
                assert ha[k] == pytest.approx(hb[k], rel=1e-4, abs=1e-7), (ls.name, k)
        with torch.no_grad():
            np.testing.assert_allclose(
                together[i].model(x).numpy(), alone.model(x).numpy(), atol=1e-5, rtol=1e-4
            )


def test_settings_that_stop_members_apart_are_refused() -> None:
    d = _data(n_traj=4, T=10)
    ls = LossSet(name="l1", terms=("L1",))
    ts = TrainSettings(epochs=3, val_fraction=0.25, patience=2)
    with pytest.raises(ValueError, match="one by one"):
        train_ensemble(d, P, ls, MS, ts, [0, 1])


# ---- through the command line --------------------------------------------------------------
TIMING = re.compile(r"(_ms$|_cpu_s$|wall_s$|cpu_time_ratio|^latency|^timing/)")


@pytest.mark.slow
def test_ensemble_job_logs_the_runs_of_separate_jobs(tmp_path, tiny_cache) -> None:
    """``ensemble_controllers=[no7,no1] ensemble_seeds=[0,1]``: one job, four MLflow runs,
    each with the metrics that the job of that controller and seed alone logs (float
    tolerance: the batched training rounds differently); checked for two of them (each
    controller, each seed). The
    members are composed with the command line's ``hydra.searchpath`` (an experiment of one's
    own: ``+experiment=ablation -m`` on a system or experiment from a conf folder of one's own
    trains such ensembles)."""
    own = tmp_path / "own" / "experiment"
    own.mkdir(parents=True)
    (own / "ens_here.yaml").write_text("# @package _global_\ntracking:\n  experiment: ens\n")
    r = run_cli(
        [
            *TINY,
            tiny_cache,
            "ensemble_controllers=[no7,no1]",
            "ensemble_seeds=[0,1]",
            f"hydra.searchpath=[file://{own.parent}]",
            "+experiment=ens_here",
        ],
        tmp_path,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    for c, s in (("no7", 0), ("no1", 1)):  # each controller and each seed once
        args = [*TINY, tiny_cache, f"controller={c}", f"seed={s}", "tracking.experiment=one"]
        r = run_cli(args, tmp_path)
        assert r.returncode == 0, r.stderr[-3000:]
    client, ens = mlflow_runs(tmp_path / "mlflow.db", "ens")
    _, one = mlflow_runs(tmp_path / "mlflow.db", "one")
    assert sorted((x.data.tags["controller"], x.data.tags["seed"]) for x in ens) == [
        ("no1", "0"), ("no1", "1"), ("no7", "0"), ("no7", "1"),
    ]  # fmt: skip
    alone = {(x.data.tags["controller"], x.data.tags["seed"]): x.data.metrics for x in one}
    for x in ens:
        assert x.info.status == "FINISHED"
        assert x.data.params["loss_set.name"] == ("l1" if x.data.tags["controller"] == "no1"
                                                 else "l1_l2_l3aux")  # fmt: skip
        key = (x.data.tags["controller"], x.data.tags["seed"])
        if key not in alone:
            continue
        want, got = alone[key], x.data.metrics
        assert set(got) == set(want)
        keys = [k for k in got if not TIMING.search(k)]
        bad = {
            k: (got[k], want[k]) for k in keys if not np.isclose(got[k], want[k], 1e-3, 1e-4, True)
        }
        assert not bad, bad
        assert x.data.params["seed"] == x.data.tags["seed"]
        # the member's per-epoch history (written in one batch) is the separate job's
        one_id = next(o.info.run_id for o in one if (o.data.tags["controller"],
                                                     o.data.tags["seed"]) == key)  # fmt: skip
        for k in ("train/loss", "train/L1"):
            h, w = (client.get_metric_history(i, k) for i in (x.info.run_id, one_id))
            assert [m.step for m in h] == [m.step for m in w] == list(range(len(w))) != []
            assert np.allclose([m.value for m in h], [m.value for m in w], 1e-3, 1e-6)


# A tuning study of ensemble jobs tells each trial the mean over its seeds' runs (and logs it
# on the trial's run): tests/test_tune_cli.py::test_an_ensemble_study_tunes_on_each_members_proof


def test_bad_ensemble_seeds_exit_2_and_leave_nothing(tmp_path, monkeypatch, capsys) -> None:
    # in this process (the command's own main, sys.argv set): refused before any work
    from pimpcs.cli.main import main
    from tests.refusals import run_hydra

    for bad in ("ensemble_seeds=[0,0]", "ensemble_seeds=[]", "ensemble_seeds=[-1]",
                "ensemble_controllers=[no1,no9]", "ensemble_controllers=[no2,no2]"):  # fmt: skip
        code, err = run_hydra(main, "pimpcs", [*TINY, bad], tmp_path, monkeypatch, capsys)
        key = bad.split("=")[0]
        assert code == 2 and f"{key}=" in err, (bad, err[-2000:])
    assert "no1" in err and "no8" in err  # what is valid
    args = [*TINY, "ensemble_seeds=[0,1]", "train.val_fraction=0.2", "train.patience=3"]
    code, err = run_hydra(main, "pimpcs", args, tmp_path, monkeypatch, capsys)
    assert code == 2 and "no early stopping" in err, err[-2000:]
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / ".cache").exists()
