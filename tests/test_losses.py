import numpy as np
import pytest
import torch

from pimpcs.learn.losses import LossSet, loss_terms, total_loss
from pimpcs.systems.planar_quadrotor import NX, QuadrotorParams, euler_step
from tests.reference import control_loss, dynamics_loss, feasibility_loss, lyapunov_loss

P_ID = torch.eye(NX, dtype=torch.float64)


class Const(torch.nn.Module):
    """A 'model' returning given corrections, to put the losses at known points."""

    def __init__(self, u: torch.Tensor) -> None:
        super().__init__()
        self.u = u

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.u[: len(s)]


def _batch(params, n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, NX, generator=g, dtype=torch.float64)
    s[:, 1] = s[:, 1].abs() + 1
    u = 0.1 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    return s, u, euler_step(s, u, params)


def test_control_loss_zero_iff_match():
    u = torch.randn(8, 2)
    assert control_loss(u, u) == 0
    assert control_loss(u + 0.1, u) == pytest.approx(0.02, rel=1e-5)


def test_dynamics_loss_zero_on_consistent_data_positive_otherwise(params):
    s, u, sp = _batch(params)
    terms = loss_terms(Const(u), params, LossSet("t", ("L1", "L2")), s, u, sp)
    assert terms["L1"] == 0 and terms["L2"] < 1e-28
    terms = loss_terms(Const(u + 0.05), params, LossSet("t", ("L1", "L2")), s, u, sp)
    assert terms["L1"] > 0 and terms["L2"] > 0


def test_dynamics_loss_scaling():
    a, b = torch.zeros(4, NX), torch.ones(4, NX)
    scale = torch.full((NX,), 2.0)
    assert dynamics_loss(a, b) == NX
    assert dynamics_loss(a, b, scale) == pytest.approx(NX / 4)


def test_lyapunov_loss_zero_when_decreasing_positive_when_increasing():
    s = torch.tensor([[1.0, 2, 0, 0, 0, 0]], dtype=torch.float64)
    assert lyapunov_loss(s, 0.5 * s, P_ID) == 0
    assert lyapunov_loss(s, s, P_ID) == 0  # no increase
    # V(2s) - V(s) = 3 * 5 = 15 -> squared hinge 225
    assert lyapunov_loss(s, 2 * s, P_ID).item() == pytest.approx(225.0)


def test_feasibility_penalises_negative_height_only(params):
    sp = torch.zeros(3, NX)
    sp[:, 1] = torch.tensor([1.0, 0.0, 2.0])
    assert feasibility_loss(sp, params) == 0  # flying and on the ground are fine
    sp[0, 1] = -0.3
    assert feasibility_loss(sp, params).item() == pytest.approx(0.09 / 3)


def test_aux_terms_use_aux_states_plain_terms_do_not(params):
    s, u, sp = _batch(params, 8)
    # aux states that the zero controller drives below ground: hovering at y=0.01 falling fast
    s_aux = torch.zeros(4, NX, dtype=torch.float64)
    s_aux[:, 1], s_aux[:, 4] = 0.01, -2.0
    model = Const(torch.cat([u, torch.zeros(4, 2, dtype=torch.float64)]))
    t_plain = loss_terms(model, params, LossSet("a", ("L1", "L4")), s, u, sp, s_aux, P_ID)
    t_aux = loss_terms(model, params, LossSet("b", ("L1", "L4~")), s, u, sp, s_aux, P_ID)
    assert t_plain["L4"] == 0
    assert t_aux["L4~"] > 0


def test_total_loss_weights(params):
    ls = LossSet("t", ("L1", "L2"), w1=2.0, w2=10.0)
    t = {"L1": torch.tensor(1.0), "L2": torch.tensor(3.0)}
    assert total_loss(ls, t).item() == 32.0


@pytest.mark.parametrize(
    "terms,msg", [(("L1", "L9"), "unknown term"), (("L3", "L3~"), "not both"), ((), "unknown")]
)
def test_bad_loss_sets(terms, msg):
    with pytest.raises(ValueError, match=msg):
        LossSet("bad", terms)


def test_negative_weight_rejected():
    with pytest.raises(ValueError, match="weights.w2"):
        LossSet("x", ("L1",), w2=-1.0)


def test_torch_euler_matches_numpy(params):
    s, u, sp = _batch(params)
    np.testing.assert_allclose(sp.numpy(), euler_step(s.numpy(), u.numpy(), QuadrotorParams()))


def test_euler_prediction_saturates_like_the_plant_with_a_straight_through_gradient(params):
    from pimpcs.systems.planar_quadrotor import euler_step

    p = params
    s = torch.tensor([[0.0, 5.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    u_c = torch.tensor([[50.0, -50.0]], dtype=torch.float64, requires_grad=True)
    sp = euler_step(s, u_c, p)
    # by hand: the rotors are clipped to [u_max, u_min] = [2mg, 0]; theta = 0
    u_r, u_l = 2 * p.m * p.g, 0.0
    expect = [0, 5.0, 0, 0, p.dt_c * ((u_r + u_l) / p.m - p.g), p.dt_c * p.L * (u_r - u_l) / p.J]
    np.testing.assert_allclose(sp.detach().numpy()[0], expect, rtol=1e-12)
    # an exact clamp would give zero gradient here; straight-through keeps the signal
    sp[0, 5].backward()
    np.testing.assert_allclose(u_c.grad.numpy()[0], [p.dt_c * p.L / p.J, -p.dt_c * p.L / p.J])
