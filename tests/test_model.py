import numpy as np
import pytest
import torch

from pimpcs.expert.data import Dataset
from pimpcs.learn.losses import LossSet
from pimpcs.learn.model import MLP, ModelSettings, StackedMLP, export_torchscript, n_parameters
from pimpcs.learn.train import TrainingDiverged, TrainSettings, train


def test_paper_architecture_has_312_parameters():
    m = MLP(ModelSettings(), 6, 2)
    assert n_parameters(m) == 312
    linears = [x for x in m.net if isinstance(x, torch.nn.Linear)]
    assert [lin.out_features for lin in linears] == [10, 10, 10, 2]
    assert sum(isinstance(x, torch.nn.Sigmoid) for x in m.net) == 3


def test_configurable_architecture():
    m = MLP(ModelSettings(hidden=16, depth=2, activation="tanh"), 6, 2)
    assert n_parameters(m) == 6 * 16 + 16 + 16 * 16 + 16 + 16 * 2 + 2
    with pytest.raises(ValueError, match="sigmoid"):
        ModelSettings(activation="gelu6")


@pytest.mark.parametrize(
    "st", [ModelSettings(), ModelSettings(hidden=7, depth=1, activation="elu")]
)
def test_stacked_mlp_is_each_member_on_its_rows(st, rng):
    """Member i of the stack maps x[i] as MLP i does, its gradient reaches only its own
    weights, and unstack writes the stack's weights back into the modules."""
    s, u = rng.normal(size=(300, 6)) * 2, rng.normal(size=(300, 2))
    models = []
    for seed in range(3):
        torch.manual_seed(seed)
        m = MLP(st, 6, 2).double()
        m.set_normalization(s + seed, u * (seed + 1))
        models.append(m)
    st_ = StackedMLP(models)
    x = torch.as_tensor(rng.normal(size=(3, 40, 6)))
    y = st_(x)
    assert y.shape == (3, 40, 2)
    for i, m in enumerate(models):
        torch.testing.assert_close(y[i], m(x[i]), rtol=0, atol=1e-12)
    y[1].sum().backward()
    for W in st_.weights:
        assert W.grad[0].abs().max() == 0 and W.grad[2].abs().max() == 0
        assert W.grad[1].abs().max() > 0
    with torch.no_grad():
        for W in st_.weights:
            W.mul_(2.0)
    st_.unstack(models)
    for i, m in enumerate(models):
        torch.testing.assert_close(st_(x)[i], m(x[i]), rtol=0, atol=1e-12)


def test_normalisation_maps_raw_units(rng):
    s = rng.normal(size=(500, 6)) * 3 + 1
    u = rng.normal(size=(500, 2)) @ np.array([[1.0, 0.9], [0.0, 0.2]]) + 0.5
    m = MLP(ModelSettings(), 6, 2).double()
    m.set_normalization(s, u)
    scale = m.u_scale.numpy()
    np.testing.assert_allclose(scale @ scale.T, np.cov(u.T), rtol=1e-8)  # whitening of u


def _tiny_data(rng, n=300):
    s = rng.normal(size=(n, 6))
    s[:, 1] = np.abs(s[:, 1]) + 1
    u = 0.1 * np.tanh(s[:, [0, 3]] + s[:, [2, 5]])  # a learnable policy
    return Dataset(s=s, u_c=u, s_plus=s + 0.01, traj=np.zeros(n, int), k=np.arange(n))


def test_training_is_deterministic_and_reduces_loss(params, rng):
    d = _tiny_data(rng)
    ts = TrainSettings(epochs=40, batch_size=32, lr=1e-2)
    a = train(d, params, LossSet("l1", ("L1",)), ModelSettings(), ts, seed=3, show_progress=False)
    b = train(d, params, LossSet("l1", ("L1",)), ModelSettings(), ts, seed=3, show_progress=False)
    assert a.history == b.history
    assert a.history[-1]["L1"] < 0.5 * a.history[0]["L1"]
    for pa, pb in zip(a.model.parameters(), b.model.parameters()):
        assert torch.equal(pa, pb)


def test_divergence_raises(params, rng):
    d = _tiny_data(rng)
    d.u_c[0, 0] = np.nan  # poisoned data -> NaN loss
    with pytest.raises(TrainingDiverged, match="epoch 0"):
        train(
            d,
            params,
            LossSet("l1", ("L1",)),
            ModelSettings(normalize=False),
            TrainSettings(epochs=2),
            seed=0,
            show_progress=False,
        )


def test_exported_controller_reproduces_model(params, rng, tmp_path):
    d = _tiny_data(rng)
    res = train(
        d,
        params,
        LossSet("l1", ("L1",)),
        ModelSettings(),
        TrainSettings(epochs=2),
        seed=0,
        show_progress=False,
    )
    path = tmp_path / "controller.pt"
    export_torchscript(res.model, str(path))
    loaded = torch.jit.load(str(path))
    x = torch.as_tensor(rng.normal(size=(64, 6)), dtype=torch.float32)
    with torch.no_grad():
        out, ref = loaded(x), res.model(x)
    assert out.dtype == torch.float32 and out.shape == (64, 2)
    assert torch.equal(out, ref)


@pytest.mark.parametrize("bad", [{"epochs": 0}, {"lr": -1.0}, {"dtype": "float16"}])
def test_bad_train_settings(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        TrainSettings(**bad)
