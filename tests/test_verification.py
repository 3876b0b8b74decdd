"""The verifier (pimpcs.verification): a closed-form level, a planted hole, soundness on 10^6
samples, tampered certificates, the interval arithmetic, CEGIS on a tiny case, the command."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import torch

from pimpcs.systems.base import System, backend
from pimpcs.verification import certificate
from pimpcs.verification.elementary import icos, iexp, isin, sigmoid
from pimpcs.verification.enclosure import ClosedLoop, Network, quad
from pimpcs.verification.falsify import falsify, in_set
from pimpcs.verification.intervals import Iv
from pimpcs.verification.region import prove_region

ALPHA = 1e-3


@dataclass(frozen=True)
class Decoupled(System):
    """Two unstable scalar plants ``x_i' = a_i x_i + u_i``, ``|u_i| <= 1``."""

    name: ClassVar[str] = "decoupled"
    state_names: ClassVar[tuple[str, ...]] = ("x1", "x2")
    input_names: ClassVar[tuple[str, ...]] = ("u1", "u2")
    dt_c: float = 0.1
    a1: float = 0.5
    a2: float = 1.0

    def f(self, s, u, w=None, q=None):
        _, _, c, stack = backend(s)
        return stack([self.a1 * c(s, 0) + c(u, 0), self.a2 * c(s, 1) + c(u, 1)])

    u_e = property(lambda self: np.zeros(2))
    u_lower = property(lambda self: -np.ones(2))
    u_upper = property(lambda self: np.ones(2))


@dataclass(frozen=True)
class Integrators(System):
    """``x_i' = u_i`` with the fixed stabiliser ``K = -2 I``."""

    name: ClassVar[str] = "integrators"
    state_names: ClassVar[tuple[str, ...]] = ("x1", "x2")
    input_names: ClassVar[tuple[str, ...]] = ("u1", "u2")
    dt_c: float = 0.1

    def f(self, s, u, w=None, q=None):
        _, _, c, stack = backend(s)
        return stack([c(u, 0), c(u, 1)])

    u_e = property(lambda self: np.zeros(2))
    K = property(lambda self: -2.0 * np.eye(2))
    u_lower = property(lambda self: -10.0 * np.ones(2))
    u_upper = property(lambda self: 10.0 * np.ones(2))
    aux_halfwidth = property(lambda self: (0.5, 0.5))


def closed_form_level(
    sy: Decoupled, k: tuple[float, float], p: tuple[float, float], N: int
) -> float:
    """The largest c with V(F(s)) <= (1-alpha) V(s) on {V <= c}, V = p1 x1^2 + p2 x2^2, for
    u_i = clip(-k_i x_i): per axis, RK4's exact linear recursion; saturated, the decrease holds
    up to x* = Gamma / (Phi - sqrt(1-alpha)); a violation needs |x_i| > x_i*, so
    c* = min_i p_i x_i*^2 (attained on an axis)."""
    h, q, out = sy.dt_c / N, np.sqrt(1 - ALPHA), []
    for a, ki, pi in zip((sy.a1, sy.a2), k, p):
        z = a * h
        R = 1 + z + z * z / 2 + z**3 / 6 + z**4 / 24
        S = 1 + z / 2 + z * z / 6 + z**3 / 24
        Phi, Gam = R**N, h * S * (R**N - 1) / (R - 1)
        assert abs(Phi - Gam * ki) < q  # the linear region contracts
        xs = Gam / (Phi - q)
        assert xs > 1 / ki  # the decrease ends inside the saturated region
        out.append(pi * xs * xs)
    return min(out)


def sysjson(sy: System) -> dict:
    return {"class": f"{type(sy).__module__}:{type(sy).__qualname__}", "params": asdict(sy)}


def hole_network(beta: float = 5.0, w: float = 100.0) -> Network:
    """Zero except on the small box x1 in [0.4, 0.5], |x2| <= 0.05, where it pushes x1 outward
    with force beta (sigmoid edges of slope w, an AND neuron)."""
    W1 = np.array([[w, 0], [-w, 0], [0, w], [0, -w]], float)
    b1 = np.array([-0.4 * w, 0.5 * w, 0.05 * w, 0.05 * w])
    W2, b2 = 20.0 * np.ones((1, 4)), np.array([-70.0])
    W3, b3 = np.array([[beta], [0.0]]), np.zeros(2)
    z = np.zeros(2)
    return Network(z, np.ones(2), z, np.eye(2), ((W1, b1), (W2, b2), (W3, b3)), "sigmoid")


def sound_on_samples(cl: ClosedLoop, pr, n: int = 1_000_000, seed: int = 0) -> tuple[int, int]:
    """(violations, samples) of the proved claim on n states uniform in {V <= level}."""
    P = pr.P
    z = in_set(P, pr.level, n, np.random.default_rng(seed))
    v = quad(z, P)
    vf = quad(cl.map(z), P)
    ann = v >= pr.inner_level
    bad = ann & (vf > (1 - pr.alpha) * v + 1e-12 * v)
    # the inner set maps into the first shell's top, or into itself where it is the ball
    inner_map = pr.inner_level if pr.ball is not None else pr.shells[0].b
    bad |= ~ann & (vf > inner_map * (1 + 1e-12))
    return int(bad.sum()), n


@pytest.fixture(scope="module")
def linear_proof():
    sy = Decoupled()
    P = np.diag([1.0, 2.0])
    cstar = closed_form_level(sy, (2.0, 3.0), (1.0, 2.0), 10)
    cl = ClosedLoop(sy, Network.linear(np.diag([-2.0, -3.0])), 10)
    pr = prove_region(
        cl, P, ALPHA, c_in=cstar * 1e-3, c_max=cstar * 10, refine=6, max_boxes=100_000
    )
    return sy, cl, pr, cstar


def test_linear_plant_level_matches_closed_form(linear_proof) -> None:
    _, _, pr, cstar = linear_proof
    assert pr.level <= cstar  # never above what holds
    assert pr.level >= 0.95 * cstar  # within a few %
    assert (
        pr.falsified is not None and pr.falsified.violates and pr.falsified.v >= cstar * (1 - 1e-9)
    )


def test_proved_sets_hold_on_a_million_samples(linear_proof, hole_proof) -> None:
    for cl, pr in ((linear_proof[1], linear_proof[2]), (hole_proof[0], hole_proof[1])):
        bad, n = sound_on_samples(cl, pr)
        assert n == 1_000_000 and bad == 0


@pytest.fixture(scope="module")
def hole_proof():
    sy = Integrators()
    cl = ClosedLoop(sy, hole_network(), 10)
    cl = ClosedLoop(sy, cl.net, 10, center=cl.fixed_point())
    P = np.eye(2)
    pr = prove_region(cl, P, ALPHA, c_in=1e-3, c_max=1.0, refine=3, max_boxes=100_000)
    return cl, pr


def test_planted_hole_is_found_and_not_proved(hole_proof) -> None:
    cl, pr = hole_proof
    P = pr.P
    cex = falsify(cl, P, ALPHA, 1e-3, 1.0, n=20000, seed=1)
    s = cex.state + cl.c
    assert cex.violates and cex.ratio > 1.0
    assert 0.38 <= s[0] <= 0.52 and abs(s[1]) <= 0.07, s  # inside the hole
    hole_min_v = 0.4**2
    assert 0 < pr.level < hole_min_v  # the proof stops short of the hole
    assert pr.level < cex.v


def test_certificate_check_and_tampering(linear_proof, tmp_path: Path) -> None:
    sy, cl, pr, _ = linear_proof
    f = certificate.save(tmp_path / "c.cert.npz", cl, pr, sysjson(sy), {})
    assert certificate.check(f)["holds"]
    from pimpcs.verify import main

    assert main([f"check={f}"]) == 0

    def tampered(name: str, edit) -> Path:
        with np.load(f) as z:
            a = {k: z[k].copy() for k in z.files}
        edit(a)
        g = tmp_path / f"{name}.cert.npz"
        np.savez(g, **a)
        return g

    def raise_level(a):
        m = json.loads(str(a["meta"]))
        m["level"] *= 1.5
        a["meta"] = np.array(json.dumps(m))

    def raise_level_and_shell(a):
        raise_level(a)
        k = int(json.loads(str(a["meta"]))["shells"]) - 1
        a[f"s{k}_levels"][1] *= 1.5

    def shrink_root(a):
        a["s0_root_lo"] *= 0.5
        a["s0_root_hi"] *= 0.5

    def move_split(a):  # one box: a split moved to the edge of its box (a child grows)
        k = int(json.loads(str(a["meta"]))["shells"]) - 1
        dim, val = a[f"s{k}_dim"], a[f"s{k}_val"]
        i = int(np.flatnonzero(dim >= 0)[-1])  # the last split made
        lo, hi = _node_box(a, k, i)
        val[i] = lo[dim[i]] + 1e-9 * (hi[dim[i]] - lo[dim[i]])

    def prune(a):  # a node made a leaf: its subtree dangles
        k = int(json.loads(str(a["meta"]))["shells"]) - 1
        a[f"s{k}_dim"][0] = -1

    def weights(a):
        a["net_W0"] *= -1.0  # the feedback's sign flipped: the claim is false

    def ball_R(a):  # the ball grown into the saturation, its recorded levels kept
        m = json.loads(str(a["meta"]))
        m["ball"]["R"] *= 1.5
        a["meta"] = np.array(json.dumps(m))

    def ball_level(a):  # the ball's level raised with the shell that starts there
        m = json.loads(str(a["meta"]))
        m["ball"]["level"] *= 1.2
        a["s0_levels"][0] = m["ball"]["level"]
        a["meta"] = np.array(json.dumps(m))

    assert json.loads(str(np.load(f)["meta"]))["ball"] is not None  # the ball, then shells
    for name, edit in [
        ("ball_R", ball_R),
        ("ball_level", ball_level),
        ("level", raise_level),
        ("level_shell", raise_level_and_shell),
        ("root", shrink_root),
        ("split", move_split),
        ("prune", prune),
        ("weights", weights),
    ]:
        g = tampered(name, edit)
        assert not certificate.check(g)["holds"], name
        assert main([f"check={g}"]) != 0, name


def test_ball_on_the_linear_loop_stops_at_saturation(linear_proof) -> None:
    """The ball's bound is exact on a linear loop (remainder 0) until the clip may act: for
    u = clip(-2 x1, -3 x2) on |u_i| <= 1 and V = x1^2 + 2 x2^2 the cube around the ball (the
    sub-boxes' hull, ``|w_i| <= R``, ``x1 = w1``, ``x2 = w2 / sqrt 2``) is free of saturation
    iff R <= min(1/2, sqrt 2 / 3), i.e. up to the level 2/9; the ball proves within 5% of it and
    never beyond, and the shells carry on to the closed form's c*."""
    _, _, pr, cstar = linear_proof
    assert pr.ball is not None and pr.ball.ok
    assert 0.95 * 2 / 9 <= pr.ball.level <= 2 / 9
    assert pr.ball.bound.L < 1e-12 and pr.inner_level < 1e-100
    assert pr.shells and pr.shells[0].a == pr.ball.level and pr.level >= 0.95 * cstar


def test_ball_stops_short_of_the_planted_hole(hole_proof, tmp_path: Path) -> None:
    """The hole's network is smooth, so the ball holds near the centre, and its level stays
    below the hole's (V >= 0.16); its certificate re-checks, and grown over the hole it fails."""
    cl, pr = hole_proof
    assert pr.ball is not None and 0.05 < pr.ball.level < 0.4**2
    f = certificate.save(tmp_path / "h.cert.npz", cl, pr, sysjson(Integrators()), {})
    assert certificate.check(f)["holds"]
    with np.load(f) as z:
        a = {k: z[k].copy() for k in z.files}
    m = json.loads(str(a["meta"]))
    m["ball"]["R"] = 0.45  # reaches into the hole
    a["meta"] = np.array(json.dumps(m))
    np.savez(tmp_path / "grown.cert.npz", **a)
    assert not certificate.check(tmp_path / "grown.cert.npz")["holds"]


def _node_box(a: dict, k: int, i: int) -> tuple[np.ndarray, np.ndarray]:
    dim, val, child = a[f"s{k}_dim"], a[f"s{k}_val"], a[f"s{k}_child"]
    parent = {}
    for j in np.flatnonzero(dim >= 0):
        parent[int(child[j])], parent[int(child[j]) + 1] = (int(j), 0), (int(j), 1)
    path, n = [], i
    while n != 0:
        path.append(parent[n])
        n = parent[n][0]
    lo, hi = a[f"s{k}_root_lo"].copy(), a[f"s{k}_root_hi"].copy()
    for j, side in reversed(path):
        if side == 0:
            hi[dim[j]] = val[j]
        else:
            lo[dim[j]] = val[j]
    return lo, hi


def test_intervals_enclose_and_round_outward() -> None:
    rng = np.random.default_rng(0)
    lo = rng.uniform(-20, 20, 20000)
    hi = lo + rng.exponential(1.0, 20000)
    X = Iv(lo, hi)
    pts = lo + (hi - lo) * rng.random((16, 20000))
    for fi, fn in (
        (isin, np.sin),
        (icos, np.cos),
        (iexp, np.exp),
        (sigmoid, lambda x: 1 / (1 + np.exp(-x))),
    ):
        with np.errstate(over="ignore"):
            Y, y = fi(X), fn(pts)
        assert (Y.lo <= y.min(0)).all() and (Y.hi >= y.max(0)).all(), fi.__name__
    # 0.1 + 0.2 is not exact: the enclosure of the real sum must be strictly around the float
    s = Iv(np.array([0.1])) + Iv(np.array([0.2]))
    assert s.lo[0] < 0.1 + 0.2 < s.hi[0]
    # products and quotients of random intervals contain all products of their points
    A, B = Iv(lo, hi), Iv(hi + 0.5, hi + 2.0)
    a, b = pts, hi + 0.5 + 1.5 * rng.random((16, 20000))
    for op in ("__mul__", "__truediv__", "__sub__"):
        Y, y = getattr(A, op)(B), getattr(a, op)(b)
        assert (Y.lo <= y.min(0)).all() and (Y.hi >= y.max(0)).all(), op


def test_mean_value_bound_encloses_the_decrease() -> None:
    from pimpcs.verification.enclosure import decrease_bounds

    sy = Integrators()
    cl = ClosedLoop(sy, hole_network(), 10, u_tol=np.array([1e-6, 1e-6]))
    rng = np.random.default_rng(3)
    c = rng.uniform(-0.6, 0.6, (500, 2))
    w = rng.uniform(0.001, 0.05, (500, 2))
    r = decrease_bounds(cl, np.eye(2), ALPHA, c - w, c + w)
    pts = c + w * rng.uniform(-1, 1, (64, 500, 2))
    g = quad(cl.map(pts.reshape(-1, 2)), np.eye(2)) - (1 - ALPHA) * quad(
        pts.reshape(-1, 2), np.eye(2)
    )
    g = g.reshape(64, 500)
    assert (r["g_lo"] <= g.min(0)).all() and (r["g_hi"] >= g.max(0)).all()


def _quadrotor_loop():
    """A planar quadrotor under a sigmoid network: six units nearly linear (small input
    weights, so ``u ~ G s`` with ``G`` a discrete LQR gain of the hover linearisation, the
    plant's own stabiliser leaving the position marginal) and four random ones; centred at
    its fixed point, with a float32-sized ``u_tol``; its fitted ``P`` and whitened frame."""
    import scipy.linalg

    from pimpcs.systems.planar_quadrotor import PlanarQuadrotor
    from pimpcs.verification.frame import make_frame
    from pimpcs.verification.region import fit_closed_loop_P

    sy = PlanarQuadrotor()
    lin = ClosedLoop(sy, Network.linear(np.zeros((2, 6))), 10)
    A0 = lin.A_cl()
    eps = 1e-6
    F0 = lin.step(np.zeros((1, 6)))
    B0 = np.stack([(lin.step(np.zeros((1, 6)), eps * np.eye(2)[j][None]) - F0)[0] / eps
                   for j in range(2)], 1)  # fmt: skip
    X = scipy.linalg.solve_discrete_are(A0, B0, np.eye(6), np.eye(2))
    G = -np.linalg.solve(np.eye(2) + B0.T @ X @ B0, B0.T @ X @ A0)
    rng = np.random.default_rng(5)
    e = 0.2
    W1 = np.concatenate([e * np.eye(6), rng.normal(0, 1.0, (4, 6))])
    b1 = np.concatenate([np.zeros(6), rng.normal(0, 0.5, 4)])
    W2 = np.concatenate([G * 4 / e, rng.normal(0, 0.2, (2, 4))], 1)
    b2 = -W2[:, :6] @ np.full(6, 0.5) - W2[:, 6:] @ (1 / (1 + np.exp(-b1[6:])))
    net = Network(np.zeros(6), np.ones(6), np.zeros(2), np.eye(2), ((W1, b1), (W2, b2)), "sigmoid")
    cl = ClosedLoop(sy, net, 10, u_tol=np.array([1e-5, 1e-5]))
    cl = ClosedLoop(sy, net, 10, u_tol=cl.u_tol, center=cl.fixed_point())
    P = fit_closed_loop_P(cl)
    return cl, P, make_frame(P)


def test_whitened_bounds_enclose_sampled_values(monkeypatch) -> None:
    """Each bound of the whitened boxes, alone, is at least every sampled value on random
    boxes near and far from the centre of a nonlinear loop (the quadrotor), with the
    network's output perturbed within ``u_tol``: the closed loop's Jacobian through the hidden
    units (``ClosedLoop._step_split``) contains the sampled Jacobians, and the second-order
    form, the linearised form (its modal quadratic bound and centred cross term) and their
    minimum bound the decrease ``V(F) - (1-alpha) V``; the modal bound alone bounds the linear
    part."""
    from pimpcs.verification import enclosure, taylor
    from pimpcs.verification.enclosure import decrease_bounds

    cl, P, fr = _quadrotor_loop()
    T, n = fr.T, 6
    rng = np.random.default_rng(7)
    nb, ns = 120, 48
    u = rng.normal(size=(nb, n))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    m = u * np.exp(rng.uniform(np.log(1e-3), np.log(0.3), (nb, 1)))
    rel = np.where(np.arange(nb)[:, None] < nb // 2, 0.03, 0.3)  # half small, half large
    h = np.linalg.norm(m, axis=1, keepdims=True) * rel * rng.uniform(0.3, 1, (nb, n))
    lo, hi = m - h, m + h
    got: dict[str, np.ndarray] = {}
    so, li = taylor.second_order_upper, taylor.linearised_upper

    def spy_so(*a, **k):
        got["second"] = so(*a, **k)
        return got["second"]

    def spy_li(*a, **k):
        g, vf = li(*a, **k)
        got["lin"] = g
        return g, vf

    monkeypatch.setattr(enclosure, "second_order_upper", spy_so)
    monkeypatch.setattr(enclosure, "linearised_upper", spy_li)
    r = decrease_bounds(cl, P, ALPHA, lo, hi, fr)
    w = lo[:, None] + (hi - lo)[:, None] * rng.random((nb, ns, n))
    w[:, 0], w[:, 1] = lo, hi  # two corners
    z = w.reshape(-1, n) @ T.T
    dl = cl.tol * rng.uniform(-1, 1, (len(z), 2))
    g = quad(cl.map(z, dl), P) - (1 - ALPHA) * quad(z, P)
    g = g.reshape(nb, ns).max(1)
    for name in ("second", "lin"):
        assert (got[name] >= g).all(), name
        assert (np.isfinite(got[name]) & (got[name] < 0)).mean() > 0.3, name  # not vacuous
    assert (r["g_hi"] >= g).all()
    # the bounds are near the sampled values where boxes are small next to their distance
    small = (np.arange(nb) < nb // 2) & (np.linalg.norm(m, axis=1) < 0.03)
    V = (m * m).sum(1)
    gap = (r["g_hi"] - g)[small] / V[small]
    assert small.sum() > 10 and gap.max() < 0.02, gap.max()
    # the modal bound of the linear part alone
    A = cl.A_center() @ T
    q = taylor.quadratic_upper(A, P, ALPHA, fr, lo, hi)
    zw = w.reshape(-1, n)
    qs = quad(zw @ A.T, P) - (1 - ALPHA) * quad(zw @ T.T, P)
    assert (q >= qs.reshape(nb, ns).max(1)).all()
    # the Jacobian enclosure (d/dw and d/ddelta) contains sampled Jacobians
    B = len(lo)
    eye = np.eye(n + 2)
    d1 = np.broadcast_to(eye[:n], (B, n, n + 2))
    d0 = np.broadcast_to(eye[n:], (B, 2, n + 2))
    tol = cl.tol
    Dl = Iv(np.broadcast_to(-tol, (B, 2)), np.broadcast_to(tol, (B, 2)), d0, d0)
    F = cl.map(Iv(lo, hi, d1, d1) @ T.T, Dl, tight=True, frame=T, wbox=(lo, hi))
    Tt = torch.as_tensor(T)
    for i in range(0, B, 12):
        for j in range(4):
            x = torch.as_tensor(w[i, j])
            d = torch.as_tensor(dl.reshape(nb, ns, 2)[i, j])
            Jw, Jd = torch.autograd.functional.jacobian(
                lambda a, b: cl.map((a @ Tt.T)[None], b[None])[0], (x, d)
            )
            J = np.concatenate([Jw.numpy(), Jd.numpy()], 1)
            assert (F.dl[i] <= J + 1e-12).all() and (F.dh[i] >= J - 1e-12).all()


def test_root_box_contains_the_level_set() -> None:
    """The whitened root box is certified to contain ``{V <= b}`` (so no leaf need be OUT on
    its boundary); a box a hair smaller is not, and the check then asks for OUT leaves
    there."""
    from pimpcs.verification.frame import contains_level, level_halfwidth

    _, P, fr = _quadrotor_loop()
    b = 1e-3
    h = level_halfwidth(fr, b)
    assert h >= np.sqrt(b)
    assert contains_level(fr, b, np.full(6, -h), np.full(6, h))
    assert not contains_level(fr, b, np.full(6, -h * (1 - 1e-6)), np.full(6, h))
    # states on the level set V = b, in whitened coordinates, lie inside
    v = np.random.default_rng(0).normal(size=(10000, 6))
    Pw = fr.T.T @ P @ fr.T
    w = v * np.sqrt(b / np.einsum("bi,ij,bj->b", v, Pw, v))[:, None]
    assert np.abs(w).max() <= h


def test_network_reads_the_exported_mlp(tmp_path: Path) -> None:
    from pimpcs.learn.model import MLP, ModelSettings, export_torchscript

    torch.manual_seed(0)
    m = MLP(ModelSettings(hidden=5, depth=2), 3, 2)
    m.set_normalization(
        np.random.default_rng(0).normal(size=(50, 3)), np.random.default_rng(1).normal(size=(50, 2))
    )
    export_torchscript(m, str(tmp_path / "c.pt"))
    net = Network.from_module(torch.jit.load(str(tmp_path / "c.pt")))
    s = np.random.default_rng(2).normal(size=(100, 3))
    u_t = m(torch.as_tensor(s, dtype=torch.float32)).detach().numpy()
    err = np.abs(net(s) - u_t)
    tol = net.float32_error(s.min(0), s.max(0))
    assert (err <= tol).all() and err.max() > 0  # the float32 bound covers torch's float32
    U = net(Iv(s))
    assert (U.lo <= net(s)).all() and (U.hi >= net(s)).all()


def cegis_toy():
    """The planted hole in a trainable MLP on the integrators: ``(model, system, D, loss set,
    P, aux)`` (also ``benchmarks/bench_cegis.py --tiny``)."""
    from pimpcs.expert.data import Dataset
    from pimpcs.learn.losses import LossSet
    from pimpcs.learn.model import MLP, ModelSettings

    sy = Integrators()
    torch.manual_seed(0)
    m = MLP(ModelSettings(hidden=4, depth=2, normalize=False), 2, 2).double()
    hn = hole_network(beta=2.0)
    with torch.no_grad():
        for lin, (W, b) in zip(m.linears, hn.layers):
            lin.weight.zero_()
            lin.bias.zero_()
            lin.weight[: W.shape[0], : W.shape[1]] = torch.as_tensor(W)
            lin.bias[: len(b)] = torch.as_tensor(b)
        m.linears[1].bias[1:] = -30.0  # the unused hidden units off
    rng = np.random.default_rng(0)
    s = rng.uniform(-0.6, 0.6, (2000, 2))
    data = Dataset(s, np.zeros((2000, 2)), s, np.zeros(2000, int), np.zeros(2000, int))
    ls = LossSet("cegis", ("L1", "L3~"), w1=1.0, w3=100.0)
    aux = rng.uniform(-0.1, 0.1, (500, 2))
    return m, sy, data, ls, np.eye(2), aux


def test_cegis_grows_the_proved_level() -> None:
    from pimpcs.verification.cegis import cegis

    m, sy, data, ls, P, aux = cegis_toy()
    res = cegis(
        m, sy, data, ls, P, aux, rounds=2, epochs=20, lr=0.05, n_cex=64,
        c_in=1e-3, c_max=1.0, prove={"refine": 2, "max_boxes": 50_000}, prove_P="train",
    )  # fmt: skip
    lv = res.levels
    assert len(lv) == 3 and lv[0] < 0.16  # round 0: the hole bounds the proof
    assert lv[-1] > lv[0] and res.rounds[0]["counterexamples"] > 0
    r0 = res.rounds[0]
    assert r0["P"] == "train" and r0["worst_ratio"] > 1 - ALPHA  # the hole, above the level
    assert 0 < np.abs(r0["center"]).max() < 1e-3  # the fixed point, near the origin


def test_bench_cegis_tiny(capsys) -> None:
    """``benchmarks/bench_cegis.py --tiny``: one round on the planted hole, JSON per round."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_cegis.py"
    spec = importlib.util.spec_from_file_location("bench_cegis", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(["--tiny", "--rounds", "1"])
    printed = json.loads(capsys.readouterr().out)
    assert printed["levels"] == out["levels"] and len(out["levels"]) == 2
    for key in ("level", "inner_level", "boxes", "prove_s", "counterexamples", "wall_s"):
        assert key in printed["rounds"][0]
    assert out["levels"][1] > out["levels"][0]


def test_command_rejects_bad_input_and_writes_nothing(tmp_path: Path, capsys) -> None:
    from pimpcs.verify import main

    d = tmp_path / "ctrl"
    d.mkdir()
    (d / "controller.pt").write_bytes(b"x")
    (d / "system.json").write_text("{}")
    (d / "P.npy").write_bytes(b"x")
    cases = [
        ([f"controller_dir={d}", "alpha=2"], "alpha=2"),
        ([f"controller_dir={d}", "alpha=nan"], "alpha=nan"),
        ([f"controller_dir={d}", "substeps=0"], "substeps=0"),
        ([f"controller_dir={d}", "P=mine"], "P=mine"),
        ([f"controller_dir={d}", "colour=red"], "colour=red"),
        ([f"controller_dir={d}", f"out={d / 'P.npy'}"], "out="),
        ([f"controller_dir={d}", f"out={d / 'system.json'}"], "out="),
        ([f"controller_dir={tmp_path / 'none'}"], "controller_dir="),
        ([f"check={tmp_path / 'none.npz'}"], "check="),
        ([], "controller_dir"),
    ]
    before = sorted(p.name for p in tmp_path.rglob("*"))
    for argv, key in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert key in err and len(err.splitlines()) == 1, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
    assert (d / "P.npy").read_bytes() == b"x"
