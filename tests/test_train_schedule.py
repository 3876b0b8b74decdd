"""Early stopping on a held-out loss and learning-rate schedules (``train.*``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pimpcs.expert.data import Dataset
from pimpcs.learn.losses import LossSet
from pimpcs.learn.model import ModelSettings
from pimpcs.learn.train import TrainSettings, train
from pimpcs.systems.planar_quadrotor import PlanarQuadrotor, euler_step

P = PlanarQuadrotor()


def _data(n_traj: int = 20, T: int = 30) -> Dataset:
    """A hand-made D: corrections that are a fixed linear function of the state."""
    rng = np.random.default_rng(0)
    s = rng.normal(size=(n_traj * T, 6)) * 0.3
    u = s[:, :2] * np.array([0.5, -0.5])
    return Dataset(
        s, u, euler_step(s, u, P), np.repeat(np.arange(n_traj), T), np.tile(np.arange(T), n_traj)
    )


LS = LossSet(name="l1", terms=("L1",))
MS = ModelSettings(hidden=8, depth=2, activation="tanh")


def _held_out_loss(model, d: Dataset, traj: np.ndarray) -> float:
    m = np.isin(d.traj, traj)
    with torch.no_grad():
        out = model(torch.as_tensor(d.s[m], dtype=torch.float32)).numpy()
    return float(((out - d.u_c[m]) ** 2).sum(-1).mean())


def test_patience_stops_early_and_keeps_the_best_held_out_weights() -> None:
    d = _data()
    ts = TrainSettings(epochs=400, batch_size=64, lr=3e-2, val_fraction=0.2, patience=5, threads=1)
    res = train(d, P, LS, MS, ts, seed=0, show_progress=False)
    vals = [h["val_loss"] for h in res.history]
    assert res.epochs < 400 and res.epochs == len(vals)
    best = int(np.argmin(vals))
    assert res.best_epoch == best and res.epochs == best + 1 + 5  # stopped 5 epochs after it
    # the kept weights are the best epoch's: their held-out L1, recomputed here, is vals[best]
    trajs = np.unique(d.traj)  # the held-out trajectories, drawn as train() documents it
    rng = np.random.default_rng([0, 2718])
    pick = rng.choice(trajs, size=round(0.2 * len(trajs)), replace=False)
    assert _held_out_loss(res.model, d, pick) == pytest.approx(vals[best], rel=1e-5)


def test_cosine_schedule_ends_at_the_floor_and_constant_is_the_default() -> None:
    d = _data(6, 20)
    ts = TrainSettings(epochs=8, batch_size=64, lr=1e-2, lr_schedule="cosine", threads=1)
    res = train(d, P, LS, MS, ts, seed=0, show_progress=False)
    lrs = [h["lr"] for h in res.history]
    # CosineAnnealingLR: lr_k = floor + (lr - floor) (1 + cos(pi k / T)) / 2 after step k
    floor = 1e-2 * ts.min_lr_factor
    want = [floor + (1e-2 - floor) * (1 + np.cos(np.pi * k / 8)) / 2 for k in range(1, 9)]
    np.testing.assert_allclose(lrs, want, rtol=1e-9)
    plain = train(d, P, LS, MS, TrainSettings(epochs=3, threads=1), seed=0, show_progress=False)
    assert "lr" not in plain.history[0] and plain.best_epoch is None and plain.epochs == 3


def test_early_stopping_needs_a_held_out_split() -> None:
    with pytest.raises(ValueError, match="train.val_fraction"):
        TrainSettings(patience=5)
    with pytest.raises(ValueError, match="plateau"):
        TrainSettings(lr_schedule="plateau")
