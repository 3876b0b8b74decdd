"""The forms of L2-L4 and the per-term diagnostics, against hand-computed cases.

The key property of the paper's L4 is structural: with the Euler successor a position's next
value ``y + dt ydot`` does not involve the control, so L4 on ``y >= 0`` has *exactly* zero
gradient however large it is. The acting forms are checked against values computed here by
hand and against finite differences; the compiled step against torch's autograd.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest
import torch

from pimpcs.learn.diagnostics import plot_shares, term_diagnostics
from pimpcs.learn.losses import PAPER_FORMS, LossForms, LossSet, row_values, term_values
from pimpcs.learn.model import MLP, ModelSettings, StackedMLP
from pimpcs.systems.base import System, array_kind, rk4, saturate, total_input
from pimpcs.systems.cartpole import CartPole
from pimpcs.systems.planar_quadrotor import PlanarQuadrotor

QUAD = PlanarQuadrotor()
ACTING = LossForms(successor="rk4", l2="matched", l3="ratio", l3_margin=0.05, l4="cbf")
D64 = torch.float64


def _net(sys, seed: int = 0) -> MLP:
    torch.manual_seed(seed)
    return MLP(ModelSettings(8, 2, "tanh"), sys.nx, sys.nu).to(D64)


def _descending(n: int = 16) -> torch.Tensor:
    """Quadrotor states just above the ground moving down (y = 1-3 cm, ydot = -0.4..-0.8)."""
    rng = np.random.default_rng(1)
    s = np.zeros((n, 6))
    s[:, 0] = rng.uniform(-0.3, 0.3, n)
    s[:, 1] = rng.uniform(0.01, 0.03, n)
    s[:, 2] = rng.uniform(-0.05, 0.05, n)
    s[:, 4] = rng.uniform(-0.8, -0.4, n)
    return torch.as_tensor(s, dtype=D64)


def _grad_norm(net: MLP, value: torch.Tensor) -> float:
    gs = torch.autograd.grad(value, list(net.parameters()), allow_unused=True)
    return math.sqrt(sum(float((g**2).sum()) for g in gs if g is not None))


def _l4(sys, net, s, forms: LossForms, term: str = "L4"):
    nu = sys.nu
    z = torch.zeros(len(s), nu, dtype=D64)
    return term_values(net, sys, {term}, s, z, s, None, None, None, forms)[term]


def test_paper_l4_on_a_position_constraint_has_exactly_zero_gradient() -> None:
    """Euler: y+ = y + dt ydot with ydot < 0 and y < dt |ydot| -> L4 > 0, gradient exactly 0.
    The same states with an RK4 successor (y+ gains dt^2/2 ydotdot(u)) or the barrier form
    have a non-zero gradient. Cart-pole (|x| <= 1): the same with x just inside the track."""
    net = _net(QUAD)
    s = _descending()
    y_plus = s[:, 1] + QUAD.dt_c * s[:, 4]  # by hand
    l4 = _l4(QUAD, net, s, PAPER_FORMS)
    assert float(l4.detach()) == pytest.approx(float((torch.relu(-y_plus) ** 2).mean()), rel=1e-12)
    assert float(l4.detach()) > 1e-4
    assert _grad_norm(net, l4) == 0.0
    assert _grad_norm(net, _l4(QUAD, net, s, LossForms(successor="rk4"))) > 0
    assert _grad_norm(net, _l4(QUAD, net, s, LossForms(l4="cbf"))) > 0

    cp = CartPole()
    netc = _net(cp)
    sc = torch.tensor([[0.99, 0.0, 0.8, 0.0], [-0.995, 0.1, -0.6, 0.0]], dtype=D64)
    l4c = _l4(cp, netc, sc, PAPER_FORMS)
    assert float(l4c) > 0 and _grad_norm(netc, l4c) == 0.0
    assert _grad_norm(netc, _l4(cp, netc, sc, LossForms(successor="rk4"))) > 0


def test_barrier_form_by_hand() -> None:
    """b = y + tau ydot for y >= 0; at theta = 0 under Euler: y+ = y + dt ydot,
    ydot+ = ydot + dt ((u_R + u_L)/m - g), and the row is max((1-gamma) b - b+, 0)^2."""
    tau, gamma, dt, m, g = 0.5, 0.1, QUAD.dt_c, QUAD.m, QUAD.g
    s = torch.tensor([[0.0, 0.2, 0.0, 0.0, -1.0, 0.0]], dtype=D64)
    v = torch.tensor([[1.0, 1.5]], dtype=D64)  # applied thrusts
    forms = LossForms(l4="cbf", cbf_tau=tau, cbf_gamma=gamma)
    sp = s + dt * QUAD.f(s, v)
    row = row_values(s, None, v, None, None, None, None, QUAD, forms, {3})[3]
    acc = 2.5 / m - g
    b0 = 0.2 + tau * -1.0
    y1, yd1 = 0.2 + dt * -1.0, -1.0 + dt * acc
    b1 = y1 + tau * yd1
    assert float(sp[0, 4]) == pytest.approx(yd1)
    assert float(row[0]) == pytest.approx(max((1 - gamma) * b0 - b1, 0.0) ** 2, rel=1e-12)
    assert float(row[0]) > 0


def test_acting_rows_match_finite_differences_in_the_input() -> None:
    """d row / d v of every acting row (L2 matched, L3 ratio, L4 cbf; RK4 successor) by
    central differences in float64."""
    rng = np.random.default_rng(3)
    s = torch.as_tensor(rng.normal(size=(5, 6)) * 0.3 + [0, 0.1, 0, 0, -0.5, 0], dtype=D64)
    v = torch.tensor(rng.uniform(1.5, 3.5, size=(5, 2)), dtype=D64, requires_grad=True)
    uc = torch.as_tensor(rng.normal(size=(5, 2)), dtype=D64)
    A = rng.normal(size=(6, 6))
    P = torch.as_tensor(A @ A.T + np.eye(6), dtype=D64)
    forms = LossForms(successor="rk4", l2="matched", l3="ratio", l3_margin=0.5, l4="cbf",
                      cbf_gamma=0.9)  # fmt: skip
    for k in (1, 2, 3):
        rows = row_values(s, v, v, uc, None, P, None, QUAD, forms, {k})[k]
        (g,) = torch.autograd.grad(rows.sum(), v)
        assert float(g.abs().max()) > 0, k
        h = 1e-6
        for j in range(2):
            e = torch.zeros_like(v)
            e[:, j] = h
            with torch.no_grad():
                up = row_values(s, v + e, v + e, uc, None, P, None, QUAD, forms, {k})[k]
                dn = row_values(s, v - e, v - e, uc, None, P, None, QUAD, forms, {k})[k]
            np.testing.assert_allclose(g[:, j].numpy(), ((up - dn) / (2 * h)).numpy(),
                                       rtol=1e-5, atol=1e-9)  # fmt: skip


def test_ratio_l3_does_not_depend_on_the_scale_of_P() -> None:
    """Paper L3 scales with the square of P's scale (x100 -> x1e4); the ratio form is the
    same for P and 100 P, and by hand max(V+/(V + eps trP) - (1 - margin), 0)^2."""
    rng = np.random.default_rng(4)
    s = torch.as_tensor(rng.normal(size=(64, 6)), dtype=D64)
    P = torch.as_tensor(np.diag(rng.uniform(0.5, 2.0, 6)), dtype=D64)
    ratio = LossForms(l3="ratio", l3_margin=0.05)
    v = torch.zeros(64, 2, dtype=D64)
    paper = [row_values(s, None, v, None, None, k * P, None, QUAD, PAPER_FORMS, {2})[2]
             for k in (1.0, 100.0)]  # fmt: skip
    # the successor is QUAD's Euler step under v; compare to it through quadratic forms by hand
    assert float(paper[1].mean()) == pytest.approx(1e4 * float(paper[0].mean()), rel=1e-9)
    r1, r100 = (row_values(s, None, v, None, None, k * P, None, QUAD, ratio, {2})[2]
                for k in (1.0, 100.0))  # fmt: skip
    np.testing.assert_allclose(r1.numpy(), r100.numpy(), rtol=1e-12)
    pred = s + QUAD.dt_c * QUAD.f(s, v)
    V = lambda x: ((x @ P) * x).sum(-1)  # noqa: E731
    hand = torch.relu(V(pred) / (V(s) + 1e-4 * float(P.trace())) - 0.95) ** 2
    np.testing.assert_allclose(r1.numpy(), hand.numpy(), rtol=1e-12)


def test_matched_l2_has_no_floor_at_perfect_imitation() -> None:
    """A 'network' that returns the expert's u_c exactly: the matched L2 and its gradient
    are exactly 0, while the paper's L2 against the plant's RK4-substep successor keeps the
    Euler-vs-plant mismatch (> 0) that no network can change."""
    rng = np.random.default_rng(5)
    s = torch.as_tensor(rng.normal(size=(32, 6)) * 0.3 + [0, 1, 0, 0, 0, 0], dtype=D64)
    uc = torch.as_tensor(rng.normal(size=(32, 2)) * 0.3, dtype=D64)
    table = {tuple(r.tolist()): u for r, u in zip(s, uc)}

    class Lookup(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.shift = torch.nn.Parameter(torch.zeros(2, dtype=D64))

        def forward(self, x):
            return torch.stack([table[tuple(r.tolist())] for r in x]) + self.shift

    net = Lookup()
    v = saturate(total_input(s, uc, QUAD), QUAD)
    sp = s.clone()
    for _ in range(10):  # the plant: RK4 substeps
        sp = rk4(sp, v, QUAD, QUAD.dt_c / 10)
    matched = term_values(net, QUAD, {"L2"}, s, uc, sp, forms=LossForms(l2="matched"))["L2"]
    assert float(matched) == 0.0
    assert _grad_norm(net, matched) == 0.0
    paper = term_values(net, QUAD, {"L2"}, s, uc, sp)["L2"]
    assert float(paper) > 1e-6


def test_diagnostics_by_hand_on_a_linear_model() -> None:
    """A linear 'network' u = A s: L1's gradient with respect to A is, by hand,
    (2/B) sum_i (A s_i - u_c,i) s_i'; its norm, share 1 and cosine 1 alone; with L4 of the
    paper on descending states beside it, L4 has value > 0, active where y + dt ydot < 0, and
    gradient 0."""

    class Linear(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.A = torch.nn.Parameter(torch.full((2, 6), 0.1, dtype=D64))

        def forward(self, x):
            return x @ self.A.T

    net = Linear()
    s = _descending(8)
    uc = torch.ones(8, 2, dtype=D64)
    ls = LossSet("l1_l4", ("L1", "L4"), w1=1.0, w4=100.0)
    d = term_diagnostics(net, QUAD, [ls], s, uc, s)[0]
    with torch.no_grad():
        grad = 2.0 / 8 * (s @ net.A.T - uc).T @ s
    assert d["L1/grad_norm"] == pytest.approx(float(grad.norm()), rel=1e-12)
    assert d["L1/grad_share"] == pytest.approx(1.0) and d["L1/grad_cos"] == pytest.approx(1.0)
    below = float(((s[:, 1] + QUAD.dt_c * s[:, 4]) < 0).double().mean())  # y+ < 0, by hand
    assert d["L4/value"] > 0 and below > 0 and d["L4/active"] == below
    assert d["L4/grad_norm"] == 0.0 and d["L4/grad_share"] == 0.0
    ls_cbf = LossSet("l1_l4", ("L1", "L4"), w1=1.0, w4=100.0, forms=LossForms(l4="cbf"))
    d2 = term_diagnostics(net, QUAD, [ls_cbf], s, uc, s)[0]
    assert d2["L4/grad_norm"] > 0
    assert d2["L1/grad_share"] + d2["L4/grad_share"] == pytest.approx(1.0)


def test_diagnostics_of_a_stacked_ensemble_are_each_members_own(tmp_path) -> None:
    """Member i of a stacked ensemble gets the diagnostics it has when computed alone."""
    models = [_net(QUAD, seed) for seed in (0, 1)]
    s = _descending(12)
    uc = torch.ones(12, 2, dtype=D64)
    rng = np.random.default_rng(2)
    A = rng.normal(size=(6, 6))
    P = torch.as_tensor(A @ A.T + np.eye(6), dtype=D64)
    lss = [LossSet("a", ("L1", "L2", "L3"), forms=ACTING), LossSet("b", ("L1", "L4"),
                                                                  forms=ACTING)]  # fmt: skip
    st = StackedMLP(models)
    both = term_diagnostics(st, QUAD, lss, s.expand(2, -1, -1), uc.expand(2, -1, -1),
                            s.expand(2, -1, -1), None, P)  # fmt: skip
    for m, q, d in zip(models, lss, both):
        alone = term_diagnostics(m, QUAD, [q], s, uc, s, None, P)[0]
        assert d.keys() == alone.keys()
        for k in d:
            assert d[k] == pytest.approx(alone[k], rel=1e-9, abs=1e-15), k
    hist = [{"epoch": e, **both[0]} for e in (0, 10, 20)]
    assert plot_shares(hist, tmp_path / "shares.png").stat().st_size > 1000


def test_compiled_step_equals_torch_with_the_acting_forms() -> None:
    """The generated C of the acting forms (RK4, matched, ratio, barrier) against autograd."""
    from pimpcs.learn.compiled import CompiledStep, KernelSpec, base_terms, term_columns
    from pimpcs.learn.losses import TERMS
    from tests.test_compiled import _problem

    ms = ModelSettings(10, 2, "tanh")
    lss = [
        LossSet("full", ("L1", "L2", "L3~", "L4~"), 1.0, 1e3, 1e2, 1e3, forms=ACTING),
        LossSet("d", ("L1", "L2", "L3", "L4"), 1.0, 10.0, 1.0, 1e2, forms=ACTING),
    ]
    models, prob = _problem(QUAD, ms, lss, "float64", 37, 11)
    union = set().union(*(q.terms for q in lss))
    order = [t for t in TERMS if t in union]
    st = StackedMLP(models)
    D, nx, nu = prob["D"], QUAD.nx, QUAD.nu
    b = D.index_select(0, prob["idx"].reshape(-1)).view(*prob["idx"].shape, D.shape[1])
    a = prob["aidx"]
    sa = prob["A"].index_select(0, a.reshape(-1)).view(*a.shape, nx)
    terms = term_values(st, QUAD, union, b[..., :nx], b[..., nx : nx + nu], b[..., nx + nu :],
                        sa, prob["P"], prob["scale"], ACTING)  # fmt: skip
    W = torch.tensor([[q.weight(t) if t in q.terms else 0.0 for t in order] for q in lss],
                     dtype=D.dtype)  # fmt: skip
    (W * torch.stack([terms[t] for t in order], -1)).sum().backward()
    g_ref = [t.grad for t in (*st.weights, *st.biases)]

    st2 = StackedMLP(models)
    wd = torch.tensor([[q.weight(t) if t in q.terms else 0.0 for t in ("L1", "L2", "L3", "L4")]
                       for q in lss], dtype=D64)  # fmt: skip
    wa = torch.tensor([[q.weight(t) if t in q.terms else 0.0 for t in ("L3~", "L4~")]
                       for q in lss], dtype=D64)  # fmt: skip
    ks = KernelSpec(QUAD, 10, 2, "tanh", base_terms(order), "float64", ACTING)
    step = CompiledStep(st2, ks, D, prob["A"], prob["P"], prob["scale"], wd, wa, None)
    cols = term_columns(step(prob["idx"], a).copy(), order, 37, 11)
    for gc, gr in zip((t.grad for t in step.params), g_ref):
        np.testing.assert_allclose(gc.numpy(), gr.numpy(), rtol=0,
                                   atol=1e-10 * float(gr.abs().max()))  # fmt: skip
    for i, q in enumerate(lss):
        for j, t in enumerate(order):
            if t in q.terms:
                assert cols[i, j] == pytest.approx(float(terms[t][i]), rel=1e-9, abs=1e-14)


def test_bad_forms_name_the_key() -> None:
    with pytest.raises(ValueError, match=r"loss_forms.l4='foo'.*\['paper', 'cbf'\]"):
        LossForms(l4="foo")
    with pytest.raises(ValueError, match="loss_forms.l3_margin"):
        LossForms(l3_margin=1.5)


@dataclass(frozen=True)
class _LinearPlant(System):
    """``ds/dt = A s + B u``: the plant on which the matched L2 is a weighted L1 exactly."""

    name: ClassVar[str] = "linear"
    state_names: ClassVar[tuple[str, ...]] = ("a", "b", "c")
    input_names: ClassVar[tuple[str, ...]] = ("u1", "u2")
    dt_c: float = 0.1

    _A: ClassVar[np.ndarray] = np.array([[0.0, 1.0, 0.0], [-2.0, -0.3, 0.5], [0.1, 0.0, -1.0]])
    _B: ClassVar[np.ndarray] = np.array([[0.0, 0.2], [1.0, 0.0], [0.3, -2.0]])

    def f(self, s, u, w=None, q=None):
        if array_kind(s) == "casadi":
            import casadi as ca

            return ca.DM(self._A) @ s + ca.DM(self._B) @ u
        A, B = (torch.as_tensor(m, dtype=s.dtype) for m in (self._A, self._B))
        return s @ A.T + u @ B.T

    @property
    def u_e(self) -> np.ndarray:
        return np.array([0.5, -0.1])

    @property
    def K(self) -> np.ndarray:
        return np.array([[-1.0, 0.2, 0.0], [0.0, -0.5, 0.3]])


L1J = LossForms(l1="jacobian")


@pytest.mark.parametrize("succ", ["euler", "rk4"])
def test_jacobian_l1_equals_the_matched_l2_of_a_linear_plant(succ) -> None:
    """On a plant linear in (s, u) inside its limits the matched L2 is
    ``du' J' S^-2 J du`` with J the input Jacobian of one step (Euler: dt B; RK4: its
    polynomial in A times B), which the Jacobian-weighted L1 computes without the model's
    prediction of the network's action."""
    sys = _LinearPlant()
    rng = np.random.default_rng(3)
    s, u_c, u_hat = (torch.as_tensor(rng.normal(size=(20, k)), dtype=D64) for k in (3, 2, 2))
    scale = torch.tensor([0.3, 2.0, 0.7], dtype=D64)
    forms = LossForms(successor=succ, l2="matched", l1="jacobian")
    v = saturate(total_input(s, u_hat, sys), sys)
    l1w, l2 = row_values(s, u_hat, v, u_c, s, None, scale, sys, forms, {0, 1})[:2]
    torch.testing.assert_close(l1w, l2, rtol=1e-12, atol=1e-14)
    if succ == "euler":  # closed form: J = dt B
        r = (u_hat - u_c) @ torch.as_tensor(sys.dt_c * sys._B.T, dtype=D64) / scale
        torch.testing.assert_close(l1w, (r**2).sum(-1), rtol=1e-12, atol=1e-14)
    plain = row_values(s, u_hat, v, u_c, s, None, scale, sys, LossForms(), {0})[0]
    assert not torch.allclose(plain, l1w)  # a different metric from the plain L1


def test_jacobian_l1_is_the_matched_l2_to_second_order_on_the_quadrotor() -> None:
    """Nonlinear plant: the input Jacobian against central differences of the RK4 successor,
    and the two terms agree as the action error shrinks (relative gap O(|du|))."""
    from pimpcs.learn.losses import input_jacobian, successor

    forms = LossForms(successor="rk4", l2="matched", l1="jacobian")
    rng = np.random.default_rng(4)
    s = torch.as_tensor(rng.uniform(-0.5, 0.5, (8, 6)), dtype=D64)
    s[:, 1] += 1.0
    u_c = torch.as_tensor(rng.normal(0, 0.3, (8, 2)), dtype=D64)
    v_e = saturate(total_input(s, u_c, QUAD), QUAD)
    J = input_jacobian(s, v_e, QUAD, forms)
    h = 1e-6
    for k in range(2):
        e = torch.zeros(2, dtype=D64)
        e[k] = h
        fd = (successor(s, v_e + e, QUAD, forms) - successor(s, v_e - e, QUAD, forms)) / (2 * h)
        torch.testing.assert_close(J[..., k], fd, rtol=1e-6, atol=1e-9)
    d = torch.as_tensor(rng.normal(size=(8, 2)), dtype=D64)
    gaps = []
    for eps in (1e-2, 1e-3):
        u_hat = u_c + eps * d
        v = saturate(total_input(s, u_hat, QUAD), QUAD)
        l1w, l2 = row_values(s, u_hat, v, u_c, s, None, None, QUAD, forms, {0, 1})[:2]
        gaps.append(float(((l1w - l2).abs() / l2).max()))
    assert gaps[1] < gaps[0] / 5 and gaps[1] < 1e-2


def test_compiled_step_equals_torch_with_the_jacobian_l1() -> None:
    """The generated C of the Jacobian-weighted L1 (CasADi's Jacobian of the RK4 successor)
    against torch's forward-mode Jacobian and autograd, alone and beside the matched L2."""
    from pimpcs.learn.compiled import CompiledStep, KernelSpec, base_terms, term_columns
    from tests.test_compiled import _problem

    forms = LossForms(l1="jacobian", successor="rk4", l2="matched", l3="ratio", l4="cbf")
    ms = ModelSettings(6, 1, "sigmoid")
    lss = [LossSet("l1w", ("L1",), forms=forms), LossSet("l1w_l2", ("L1", "L2"), forms=forms)]
    models, prob = _problem(QUAD, ms, lss, "float64", 19, 0)
    st = StackedMLP(models)
    D, nx, nu = prob["D"], QUAD.nx, QUAD.nu
    b = D.index_select(0, prob["idx"].reshape(-1)).view(*prob["idx"].shape, D.shape[1])
    terms = term_values(st, QUAD, {"L1", "L2"}, b[..., :nx], b[..., nx : nx + nu],
                        b[..., nx + nu :], None, None, prob["scale"], forms)  # fmt: skip
    w = torch.tensor([[1.0, 0.0], [1.0, 1000.0]], dtype=D64)
    (w * torch.stack([terms["L1"], terms["L2"]], -1)).sum().backward()
    g_ref = [t.grad for t in (*st.weights, *st.biases)]
    st2 = StackedMLP(models)
    wd = torch.cat([w, torch.zeros(2, 2, dtype=D64)], 1)
    wa = torch.zeros(2, 2, dtype=D64)
    ks = KernelSpec(QUAD, 6, 1, "sigmoid", base_terms(["L1", "L2"]), "float64", forms)
    step = CompiledStep(st2, ks, D, None, None, prob["scale"], wd, wa, None)
    cols = term_columns(step(prob["idx"], None).copy(), ["L1", "L2"], 19, 0)
    for gc, gr in zip((t.grad for t in step.params), g_ref):
        np.testing.assert_allclose(gc.numpy(), gr.numpy(), rtol=0,
                                   atol=1e-10 * float(gr.abs().max()))  # fmt: skip
    assert cols[:, 0] == pytest.approx(terms["L1"].detach().numpy(), rel=1e-9)
    assert forms.label == "l1=jacobian/rk4/matched/ratio/cbf" and not forms.is_paper
