"""The compiled training step (``train.kernel=compiled``) against torch's autograd of the losses.

The reference is independent of the C code: :func:`pimpcs.learn.losses.term_values` on a
:class:`StackedMLP`, differentiated by torch. The lane code generator is checked against
CasADi's own evaluation of the same expressions.
"""

from __future__ import annotations

import ctypes
import logging

import casadi as ca
import numpy as np
import pytest
import torch

from pimpcs.learn import compiled
from pimpcs.learn import train as train_mod
from pimpcs.learn.compiled import CompiledStep, KernelSpec, base_terms, term_columns
from pimpcs.learn.losses import TERMS, LossSet, term_values
from pimpcs.learn.model import MLP, ModelSettings, StackedMLP
from pimpcs.learn.train import TrainSettings, train, train_ensemble
from pimpcs.systems.base import saturate, total_input
from pimpcs.systems.cartpole import CartPole
from pimpcs.systems.planar_quadrotor import PlanarQuadrotor
from pimpcs.util.ccompile import compile_c
from tests.test_train_schedule import _data

DT = {"float32": torch.float32, "float64": torch.float64}
MEMBERS = [  # the ablation's mix: with and without aux, L3 beside L3~, weights of many decades
    LossSet("full", ("L1", "L2", "L3~", "L4~"), 1.0, 1e3, 1e3, 1e4),
    LossSet("l1_l3", ("L1", "L3"), 1.0, 1.0, 5e2, 1.0),
    LossSet("mixed", ("L1", "L2", "L4", "L3~"), 1.0, 10.0, 1.0, 1e3),
]


def _problem(sys, ms: ModelSettings, lss, dtype: str, nb: int, kb: int, seed: int = 0):
    """Random members, D rows (wide corrections: the input saturates), aux rows, P, scale."""
    rng = np.random.default_rng(seed)
    nx, nu, M = sys.nx, sys.nu, len(lss)
    s = rng.normal(size=(400, nx)) * 0.5
    uc = rng.normal(size=(400, nu)) * 6.0
    sp = s + 0.05 * rng.normal(size=(400, nx))
    aux = rng.normal(size=(M * 60, nx)) * 0.3
    models = []
    for i in range(M):
        torch.manual_seed(10 + i)
        m = MLP(ms, nx, nu).to(DT[dtype])
        m.set_normalization(s, uc)
        models.append(m)
    with torch.no_grad():  # member 0's first input far above its limits: the clip acts
        models[0].u_mean[0] += 15.0

    def T(a):
        return torch.as_tensor(np.asarray(a), dtype=DT[dtype])

    A = rng.normal(size=(nx, nx))
    prob = {
        "D": torch.cat([T(s), T(uc), T(sp)], 1),
        "A": T(aux),
        "P": T(A @ A.T + np.eye(nx)),
        "scale": T(np.abs(rng.normal(size=nx)) + 0.5),
        "idx": torch.stack([torch.as_tensor(rng.permutation(400)[:nb]) for _ in range(M)]),
        "aidx": torch.stack([torch.as_tensor(rng.permutation(60)[:kb] + 60 * i) for i in range(M)])
        if kb
        else None,  # fmt: skip
    }
    return models, prob


def _torch_reference(sys, models, lss, prob):
    """Per-member term means and the gradients of sum_i (w_i . terms_i), by torch autograd."""
    union = set().union(*(q.terms for q in lss))
    order = [t for t in TERMS if t in union]
    st = StackedMLP(models)
    D, nx, nu = prob["D"], sys.nx, sys.nu
    b = D.index_select(0, prob["idx"].reshape(-1)).view(*prob["idx"].shape, D.shape[1])
    sa = None
    if prob["aidx"] is not None:
        a = prob["aidx"]
        sa = prob["A"].index_select(0, a.reshape(-1)).view(*a.shape, nx)
    terms = term_values(st, sys, union, b[..., :nx], b[..., nx : nx + nu], b[..., nx + nu :],
                        sa, prob["P"], prob["scale"])  # fmt: skip
    W = torch.tensor([[q.weight(t) if t in q.terms else 0.0 for t in order] for q in lss],
                     dtype=D.dtype)  # fmt: skip
    (W * torch.stack([terms[t] for t in order], -1)).sum().backward()
    grads = [t.grad for t in (*st.weights, *st.biases)]
    means = [
        {t: float(terms[t][i].detach()) for t in order if t in q.terms} for i, q in enumerate(lss)
    ]
    return order, grads, means, b


def _compiled(sys, ms, models, lss, order, prob, dtype, cache_root=None):
    st = StackedMLP(models)
    wd = torch.tensor([[q.weight(t) if t in q.terms else 0.0 for t in ("L1", "L2", "L3", "L4")]
                       for q in lss], dtype=DT[dtype])  # fmt: skip
    wa = torch.tensor([[q.weight(t) if t in q.terms else 0.0 for t in ("L3~", "L4~")]
                       for q in lss], dtype=DT[dtype])  # fmt: skip
    ks = KernelSpec(sys, ms.hidden, ms.depth, ms.activation, base_terms(order), dtype)
    step = CompiledStep(st, ks, prob["D"], prob["A"], prob["P"], prob["scale"], wd, wa,
                        cache_root)  # fmt: skip
    sums = step(prob["idx"], prob["aidx"]).copy()
    return step, sums


@pytest.mark.parametrize(
    "sys,ms,dtype,nb,kb",
    [
        (PlanarQuadrotor(), ModelSettings(10, 3, "sigmoid"), "float32", 37, 21),
        (PlanarQuadrotor(), ModelSettings(15, 2, "tanh"), "float32", 64, 16),
        (PlanarQuadrotor(), ModelSettings(7, 1, "elu"), "float64", 50, 9),
        (PlanarQuadrotor(), ModelSettings(12, 4, "relu"), "float32", 33, 5),
        (PlanarQuadrotor(), ModelSettings(9, 2, "softplus"), "float64", 17, 3),
        (CartPole(), ModelSettings(10, 2, "tanh"), "float64", 41, 13),
    ],
    ids=["quad-sigmoid", "quad-tanh", "quad-elu64", "quad-relu", "quad-softplus64", "cartpole64"],
)
def test_gradients_and_terms_equal_torch_autograd(sys, ms, dtype, nb, kb) -> None:
    """Partial lane blocks (nb, kb not multiples of 16), every activation, both dtypes, a second
    plant, members with different terms; the input saturates on some rows."""
    models, prob = _problem(sys, ms, MEMBERS, dtype, nb, kb)
    order, g_ref, m_ref, b = _torch_reference(sys, models, MEMBERS, prob)
    with torch.no_grad():  # the straight-through clip is exercised: some rows saturate
        u = StackedMLP(models)(b[..., : sys.nx])
        tot = total_input(b[..., : sys.nx], u, sys)
        assert (saturate(tot, sys) != tot).any()
    step, sums = _compiled(sys, ms, models, MEMBERS, order, prob, dtype)
    tol = 2e-5 if dtype == "float32" else 1e-10
    for gc, gr in zip((t.grad for t in step.params), g_ref):
        assert gc.shape == gr.shape
        scale = float(gr.abs().max())
        assert scale > 0
        np.testing.assert_allclose(gc.numpy(), gr.numpy(), rtol=0, atol=tol * scale)
    cols = term_columns(sums, order, nb, kb)
    for i, q in enumerate(MEMBERS):
        got = {t: float(cols[i, j]) for j, t in enumerate(order) if t in q.terms}
        assert got.keys() == m_ref[i].keys()
        for t in got:
            assert got[t] == pytest.approx(m_ref[i][t], rel=20 * tol, abs=1e-12), (q.name, t)


def test_control_only_without_auxiliary_rows() -> None:
    """L1 alone (no Euler step generated) and no auxiliary rows at all."""
    lss = [LossSet("l1", ("L1",)), LossSet("l1b", ("L1",))]
    ms = ModelSettings(8, 2, "sigmoid")
    models, prob = _problem(PlanarQuadrotor(), ms, lss, "float64", 45, 0)
    order, g_ref, m_ref, _ = _torch_reference(PlanarQuadrotor(), models, lss, prob)
    step, sums = _compiled(PlanarQuadrotor(), ms, models, lss, order, prob, "float64")
    for gc, gr in zip((t.grad for t in step.params), g_ref):
        np.testing.assert_allclose(gc.numpy(), gr.numpy(), rtol=1e-10, atol=1e-12)
    assert float(sums[0, 0]) / 45 == pytest.approx(m_ref[0]["L1"], rel=1e-12)


def test_training_with_the_compiled_step_follows_torch() -> None:
    """A few epochs of ``train``: the same histories and network as torch's autograd, within
    float32 rounding (the two sum the rows in different orders)."""
    d = _data(n_traj=10, T=20)
    ls = LossSet("full", ("L1", "L2", "L3~", "L4~"), w2=10.0, w3=1.0, w4=10.0)
    ms = ModelSettings(hidden=8, depth=2, activation="tanh")
    rng = np.random.default_rng(4)
    aux = rng.uniform(-0.5, 0.5, (80, 6))
    Pm = np.diag([1.0, 2.0, 3.0, 1.0, 1.0, 0.5])
    out = {}
    for k in ("compiled", "torch"):
        ts = TrainSettings(epochs=4, batch_size=64, lr=3e-3, threads=1, kernel=k)
        out[k] = train(d, PlanarQuadrotor(), ls, ms, ts, 3, Pm, aux, show_progress=False)
    for a, b in zip(out["compiled"].history, out["torch"].history):
        assert a.keys() == b.keys()
        for key in a:
            assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-7), key
    x = torch.as_tensor(rng.normal(size=(100, 6)) * 0.3, dtype=torch.float32)
    with torch.no_grad():
        np.testing.assert_allclose(out["compiled"].model(x).numpy(),
                                   out["torch"].model(x).numpy(), atol=1e-5)  # fmt: skip


def test_without_a_compiler_training_falls_back_to_torch(monkeypatch, caplog) -> None:
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    monkeypatch.setattr(train_mod, "_FALLBACK", {})
    d = _data(n_traj=6, T=20)
    ms = ModelSettings(hidden=5, depth=1, activation="tanh")  # a spec no other test builds
    ls = LossSet("l1_l2", ("L1", "L2"), w2=10.0)
    with caplog.at_level(logging.WARNING):
        a = train(d, PlanarQuadrotor(), ls, ms, TrainSettings(epochs=2, batch_size=64, threads=1),
                  0, show_progress=False)  # fmt: skip
    assert "train.kernel=compiled: cannot build the step" in caplog.text
    monkeypatch.delenv("CC")
    b = train_ensemble(d, PlanarQuadrotor(), ls, ms,
                       TrainSettings(epochs=2, batch_size=64, threads=1, kernel="torch"), [0],
                       show_progress=False)[0]  # fmt: skip
    assert a.history == b.history  # the fallback is the ensemble's torch path, bit for bit


def test_the_library_is_cached_and_verified(tmp_path) -> None:
    """Built once into the artifact cache; a damaged library is set aside and rebuilt."""
    sys, ms = PlanarQuadrotor(), ModelSettings(6, 1, "sigmoid")
    lss = [LossSet("l1_l2", ("L1", "L2"))]
    models, prob = _problem(sys, ms, lss, "float32", 20, 0)
    order = ["L1", "L2"]
    compiled._library.cache_clear()
    step, s1 = _compiled(sys, ms, models, lss, order, prob, "float32", str(tmp_path))
    entries = [p for p in (tmp_path / "kernels").iterdir() if p.is_dir() and p.name[0] != "."]
    assert len(entries) == 1 and (entries[0] / "step.so").exists()
    assert (entries[0] / "manifest.json").exists() and (entries[0] / "step.c").exists()
    so = entries[0] / "step.so"
    blob = bytearray(so.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    damaged = tmp_path / "damaged.so"  # a new file: the loaded library's pages stay intact
    damaged.write_bytes(bytes(blob))
    damaged.replace(so)
    compiled._library.cache_clear()
    step2, s2 = _compiled(sys, ms, models, lss, order, prob, "float32", str(tmp_path))
    assert list((tmp_path / "kernels" / ".corrupt").iterdir())  # the damaged entry, kept aside
    np.testing.assert_array_equal(s1, s2)


def test_lane_code_matches_casadi_on_every_operation(tmp_path) -> None:
    """The generator's C for the operations a plant may use, 16 rows at once, against CasADi's
    own evaluation of the same function."""
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    a, b, c = x[0], x[1], x[2]
    exprs = [
        ca.sin(a) * ca.cos(b) / (1 + c**2), ca.exp(-a) - ca.log(1 + b**2), ca.sqrt(c**2 + 1),
        ca.tanh(a) + ca.sinh(b) - ca.cosh(c), ca.atan2(a, b), ca.atan(c), ca.fabs(a - b),
        ca.fmin(a, b) + 2 * ca.fmax(b, c), ca.if_else(a < b, a * b, c),
        ca.power(ca.fabs(b) + 1, 1.7) + ca.power(ca.fabs(a) + 1, c),
        ca.floor(a * 3) + ca.ceil(b), ca.sign(c) * y[0],
        ca.tan(0.3 * a) + ca.asin(0.5 * ca.tanh(b)) + ca.acos(0.3 * ca.tanh(c)),
        ca.erf(a) + ca.asinh(b) + ca.atanh(0.5 * ca.tanh(c)) + ca.acosh(2 + b**2),
        ca.copysign(a, b) + ca.fmod(a * 5, 1.3) + (a <= b) + (a == a) + (b != c) - y[1] ** 2,
        ca.logic_and(a > 0, b > 0) + ca.logic_or(a > 0, c > 0) + ca.logic_not(a > 0),
    ]  # fmt: skip
    F = ca.Function("f", [x, y], [ca.vertcat(*exprs)])
    code, helpers = compiled.lane_code(F, "lanes", [True, False])
    n_out = len(exprs)
    src = compiled.kernel_template().split("static inline real act")[0]
    for k, v in {"DIM_S": 3, "DIM_U": 1, "H": 1, "NL": 1, "ACT": 0, "LANES": 16, "WMAX": 3,
                 "REAL": "double", "FLOAT": 0}.items():  # fmt: skip
        src = src.replace(f"@{k}@", str(v))
    src = src.replace("@ROWS@", compiled.lane_helpers(helpers) + "\n\n" + code)
    src += f"""
void run(const double *in, const double *par, double *out) {{
  vreal X[3], O[{n_out}];
  for (int i = 0; i < 3; i++) memcpy(&X[i], in + 16 * i, sizeof(vreal));
  lanes(X, par, O);
  for (int k = 0; k < {n_out}; k++) memcpy(out + 16 * k, &O[k], sizeof(vreal));
}}
"""
    (tmp_path / "lanes.c").write_text(src)
    lib = ctypes.CDLL(str(compile_c(tmp_path / "lanes.c", tmp_path / "lanes.so",
                                    ["-O2", "-fopenmp-simd", "-fno-math-errno"])))  # fmt: skip
    rng = np.random.default_rng(1)
    X = rng.normal(size=(3, 16))
    X[:, 0] = (0.5, 0.5, -0.2)  # a tie: a == b, for the comparisons
    par = np.array([0.7, -1.3])
    out = np.zeros((n_out, 16))
    dp = ctypes.POINTER(ctypes.c_double)
    lib.run(X.ctypes.data_as(dp), par.ctypes.data_as(dp), out.ctypes.data_as(dp))
    ref = np.array(F(X, np.tile(par[:, None], 16)))
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)


def test_an_operation_without_lane_code_is_refused() -> None:
    x = ca.SX.sym("x")
    with pytest.raises(NotImplementedError, match="OP_ERFINV has no lane code"):
        compiled.lane_code(ca.Function("f", [x], [ca.erfinv(x)]), "f", [True])
