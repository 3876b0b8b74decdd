"""The closed loop ``s+ = F(s)`` and sound enclosures of the decrease ``V(F(s)) - (1-alpha) V(s)``.

``F`` is one control period of the nominal plant as the simulator integrates it
(:func:`pimpcs.simulation.simulate.plant_step_numpy`): ``u = clip(u_e + K s + pi(s))`` held,
``substeps`` RK4 steps of the system's own vector field. The same ``F`` is written once over
three number types: numpy floats (simulation, sampling), torch float64 (gradient
falsification) and :class:`~pimpcs.verification.intervals.Iv` (the proof), because the plant's
``f`` and :func:`pimpcs.systems.base.rk4` are generic over them.

The network: the exported controller is TorchScript in float32. :class:`Network` holds its
weights as float64 (exactly the float32 values) and evaluates the network in real arithmetic;
``u_tol`` (``Network.float32_error``) bounds how far torch's float32 evaluation can be from it,
and the proof covers every network output within that tolerance (an extra input ``delta``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pimpcs.systems.base import System, rk4
from pimpcs.verification.elementary import itanh, relu, sigmoid
from pimpcs.verification.frame import v_bounds_w
from pimpcs.verification.intervals import U64, Iv, clip
from pimpcs.verification.netjac import _second, first_layer, tight_jacobian, tight_product
from pimpcs.verification.quadratic import _sum_last, quad, v_bounds
from pimpcs.verification.taylor import linearised_upper, second_order_upper

ACTS = ("sigmoid", "tanh", "relu", "identity")
U32 = 2.0**-24  # unit roundoff of float32
SPLIT_JACOBIAN = True  # the network's Jacobian through dF/du_c (ClosedLoop._step_split)
ACT_ULPS32 = 16  # torch's float32 sigmoid/tanh: a few ulps; 16 of magnitude <= 1, absolute


@dataclass(frozen=True, eq=False)
class Network:
    """``u = u_mean + u_scale @ net((s - s_mean) / s_std)``, ``net`` affine/activation layers."""

    s_mean: np.ndarray
    s_std: np.ndarray
    u_mean: np.ndarray
    u_scale: np.ndarray
    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    act: str = "sigmoid"

    def __post_init__(self) -> None:
        if self.act not in ACTS:
            raise ValueError(f"activation {self.act!r}: the verifier supports {ACTS}")

    @classmethod
    def linear(cls, G: np.ndarray) -> Network:
        """``u = G s``: one affine layer (tests, linear controllers)."""
        G = np.asarray(G, float)
        m, n = G.shape
        return cls(np.zeros(n), np.ones(n), np.zeros(m), np.eye(m), ((G, np.zeros(m)),), "identity")

    @classmethod
    def from_module(cls, model: Any) -> Network:
        """From :class:`pimpcs.learn.model.MLP` or its TorchScript export (``controller.pt``)."""
        sd = {k: v.detach().double().cpu().numpy() for k, v in model.state_dict().items()}
        kids = list(model.net.named_children())
        layers, acts = [], set()
        for name, mod in kids:
            kind = getattr(mod, "original_name", type(mod).__name__).lower()
            if kind == "linear":
                b = sd.get(f"net.{name}.bias")
                W = sd[f"net.{name}.weight"]
                layers.append((W, b if b is not None else np.zeros(W.shape[0])))
            else:
                acts.add(kind)
        if len(acts) > 1:
            raise ValueError(f"mixed activations {sorted(acts)}: the verifier takes one")
        act = acts.pop() if acts else "identity"
        return cls(sd["s_mean"], sd["s_std"], sd["u_mean"], sd["u_scale"], tuple(layers), act)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"s_mean": self.s_mean, "s_std": self.s_std, "u_mean": self.u_mean}
        out["u_scale"] = self.u_scale
        for i, (W, b) in enumerate(self.layers):
            out[f"W{i}"], out[f"b{i}"] = W, b
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray], act: str) -> Network:
        k = sum(1 for n in a if n.startswith("W"))
        layers = tuple((np.asarray(a[f"W{i}"]), np.asarray(a[f"b{i}"])) for i in range(k))
        return cls(
            *(np.asarray(a[n]) for n in ("s_mean", "s_std", "u_mean", "u_scale")), layers, act
        )

    # ---- evaluation over any number type ------------------------------------------------
    def _act(self, z: Any) -> Any:
        if isinstance(z, Iv):
            return {"sigmoid": sigmoid, "tanh": itanh, "relu": relu}.get(self.act, lambda x: x)(z)
        if type(z).__module__.startswith("torch"):
            # torch is imported where used: importing this module does not load it
            # (docs/development.md, Imports)
            import torch

            f = {"sigmoid": torch.sigmoid, "tanh": torch.tanh, "relu": torch.relu}
            return f.get(self.act, lambda x: x)(z)
        if self.act == "sigmoid":
            with np.errstate(over="ignore"):
                return 1.0 / (1.0 + np.exp(-z))
        return {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0)}.get(self.act, lambda x: x)(z)

    def __call__(self, s: Any) -> Any:
        torchy = type(s).__module__.startswith("torch")
        if torchy:
            import torch

            def mat(M: np.ndarray) -> Any:
                return torch.as_tensor(M, dtype=s.dtype)
        else:

            def mat(M: np.ndarray) -> Any:
                return M

        z = (s - mat(self.s_mean)) / mat(self.s_std)
        last = len(self.layers) - 1
        for j, (W, b) in enumerate(self.layers):
            z = z @ mat(W.T) + mat(b)
            if j < last:
                z = self._act(z)
        return z @ mat(self.u_scale.T) + mat(self.u_mean)

    def float32_error(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(nu,) a bound on ``|torch's float32 u(s) - u(s)|`` for ``s`` in the box ``[lo, hi]``.

        A priori forward error analysis: each float32 op errs by at most u32 = 2^-24 relative;
        an affine layer of fan-in k errs by gamma_k (|W| |z| + |b|); an error e entering a layer
        leaves it at most |W| L e (L the activation's Lipschitz constant: 1/4 sigmoid, 1 tanh /
        relu); activations add 16 ulps (torch's float32 sigmoid/tanh, magnitudes <= 1). The
        magnitudes are bounded with intervals over the box. Doubled for the bound's own rounding.
        """
        lip = {"sigmoid": 0.25, "tanh": 1.0, "relu": 1.0, "identity": 1.0}[self.act]
        x = Iv(np.asarray(lo, float), np.asarray(hi, float))
        mag = x.mag()
        # input cast to float32, the subtraction and the division: three roundings
        e = 3 * U32 * (mag + np.abs(self.s_mean)) / self.s_std * 2
        z = (x - self.s_mean) / self.s_std
        last = len(self.layers) - 1
        for j, (W, b) in enumerate(self.layers):
            k = W.shape[1] + 1
            zmag = z.mag() + e
            gam = k * U32 / (1 - k * U32)
            e = np.abs(W) @ e + gam * (np.abs(W) @ zmag + np.abs(b))
            z = z @ W.T + b
            if j < last:
                e = lip * e + ACT_ULPS32 * U32
                z = self._act(z)
        k = self.u_scale.shape[1] + 1
        gam = k * U32 / (1 - k * U32)
        zmag = z.mag() + e
        e = np.abs(self.u_scale) @ e + gam * (np.abs(self.u_scale) @ zmag + np.abs(self.u_mean))
        crude = 2.0 * e * (1 + 8 * U64) + 1e-30
        return np.minimum(crude, self._float32_error_telescoped(lo, hi))

    def _float32_error_telescoped(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The same bound by telescoping: with ``y_j`` torch's values after stage ``j`` (the
        input's normalisation, each affine layer, each activation, the output scaling) and
        ``Phi_j`` the exact rest of the network from stage ``j``, ``u_hat - u = sum_j
        Phi_j(y_j) - Phi_j(f_j(y_{j-1}))``, and each term is at most ``|[dPhi_j](hull)|
        delta_j`` (mean value; ``delta_j`` the stage's own rounding, ``hull`` the stage's
        range widened by the a priori accumulated error, so it holds both arguments). The
        tail Jacobians are interval products over the box, so the signs of the weights
        cancel where the a priori ``|W|`` products cannot; a smooth activation only."""
        lip = {"sigmoid": 0.25, "tanh": 1.0, "relu": 1.0, "identity": 1.0}[self.act]
        if self.act == "relu":
            return np.full(len(self.u_mean), np.inf)
        x = Iv(np.asarray(lo, float), np.asarray(hi, float))
        stages: list[tuple[str, Any, np.ndarray]] = []  # (kind, what, local rounding bound)
        acc = 3 * U32 * (x.mag() + np.abs(self.s_mean)) / self.s_std * 2  # a priori, so far
        stages.append(("in", None, acc.copy()))
        z = (x - self.s_mean) / self.s_std
        last = len(self.layers) - 1
        for j, (W, b) in enumerate(self.layers):
            k = W.shape[1] + 1
            gam = k * U32 / (1 - k * U32)
            d = gam * (np.abs(W) @ (z.mag() + acc) + np.abs(b))
            acc = np.abs(W) @ acc + d
            z = z @ W.T + b
            stages.append(("affine", W, d))
            if j < last:
                hull = Iv(z.lo - acc, z.hi + acc)
                d1 = (
                    _second(self.act, hull)[0] if self.act != "identity" else Iv(np.ones_like(z.lo))
                )
                dact = np.full_like(acc, ACT_ULPS32 * U32)
                acc = np.minimum(lip, d1.hi) * acc + dact
                z = self._act(z)
                stages.append(("act", d1, dact))
        k = self.u_scale.shape[1] + 1
        gam = k * U32 / (1 - k * U32)
        d_out = gam * (np.abs(self.u_scale) @ (z.mag() + acc) + np.abs(self.u_mean))
        # backwards: the tail Jacobian from each stage's output to u, then its effect
        J = Iv(np.asarray(self.u_scale, float))  # du/dz of the output scaling
        total = d_out.copy()
        for kind, what, d in reversed(stages):
            if kind == "affine":
                total = total + J.mag() @ d
                J = J.contract(np.asarray(what, float), "ik,kj->ij", what.shape[0])
            elif kind == "act":
                total = total + J.mag() @ d
                J = J * Iv(what.lo[None, :], what.hi[None, :])
            else:
                total = total + J.mag() @ d
        # the bound's own float64 rounding: a few dozen operations per entry, relative 2^-53
        return total * (1 + 256 * U64) + 1e-30


@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """``F(s)``: one period of the nominal plant under ``clip(u_e + K s + pi(s) + delta)``,
    ``|delta| <= u_tol`` (the float32 evaluation of ``pi``)."""

    system: System
    net: Network
    substeps: int = 10
    u_tol: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # the centre s* of V(s) = (s - s*)' P (s - s*): the learned loop's fixed point (pi(0) != 0
    # moves it off the origin); the verifier works in z = s - s*
    center: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def nx(self) -> int:
        return self.system.nx

    @property
    def nu(self) -> int:
        return self.system.nu

    @property
    def tol(self) -> np.ndarray:
        t = np.asarray(self.u_tol, float)
        return np.zeros(self.nu) if t.size == 0 else t

    @property
    def c(self) -> np.ndarray:
        t = np.asarray(self.center, float)
        return np.zeros(self.nx) if t.size == 0 else t

    def map(
        self, z: Any, delta: Any = None, tight: bool = False, frame: Any = None, wbox: Any = None
    ) -> Any:
        """``G(z) = F(z + s*) - s*``: the closed loop in coordinates centred at ``s*``.
        ``wbox``: the boxes ``(lo, hi)`` in whitened coordinates ``w`` (``z = T w``, ``T`` the
        ``frame``) that ``z`` encloses; the network's Jacobian is then taken over them
        directly (:func:`.netjac.first_layer`), not over ``z``'s bounding boxes."""
        c = self.c
        if not c.any():
            return self.step(z, delta, tight, frame, wbox)
        if type(z).__module__.startswith("torch"):
            import torch

            ct = torch.as_tensor(c, dtype=z.dtype)
            return self.step(z + ct, delta) - ct
        return self.step(z + c, delta, tight, frame, wbox) - c

    def fixed_point(self, iters: int = 30) -> np.ndarray:
        """A fixed point of ``F`` near the origin (Newton, torch float64), or the origin if
        Newton does not converge to one within the system's ``aux_halfwidth``."""
        import torch

        s = torch.zeros(self.nx, dtype=torch.float64)

        def res(x: Any) -> Any:
            return self.step(x[None])[0] - x

        for _ in range(iters):
            J = torch.autograd.functional.jacobian(res, s)
            try:
                s = s - torch.linalg.solve(J, res(s).detach())
            except RuntimeError:
                return np.zeros(self.nx)
        x = s.numpy()
        ok = np.isfinite(x).all() and float(res(s).abs().max()) < 1e-9
        near = np.all(np.abs(x) <= np.asarray(self.system.aux_halfwidth, float))
        return x if ok and near else np.zeros(self.nx)

    def _input(self, s: Any, u_c: Any) -> Any:
        sy = self.system
        if type(s).__module__.startswith("torch"):
            import torch

            K = torch.as_tensor(sy.K.T, dtype=s.dtype)
            u = torch.as_tensor(sy.u_e, dtype=s.dtype) + s @ K + u_c
            lo = torch.as_tensor(np.nan_to_num(sy.u_lower, neginf=-1e300), dtype=s.dtype)
            hi = torch.as_tensor(np.nan_to_num(sy.u_upper, posinf=1e300), dtype=s.dtype)
            return torch.minimum(torch.maximum(u, lo), hi)
        u = (s @ sy.K.T + sy.u_e) + u_c
        if isinstance(u, Iv):
            return clip(u, sy.u_lower, sy.u_upper)
        return np.clip(u, sy.u_lower, sy.u_upper)

    def step(
        self, s: Any, delta: Any = None, tight: bool = False, frame: Any = None, wbox: Any = None
    ) -> Any:
        """``F(s)`` for numpy (B, nx), torch (B, nx) or :class:`Iv` boxes (with ``delta`` the
        network-output perturbation, an :class:`Iv` of shape (B, nu) or None). ``tight``: the
        boxes are the independent variables (gradient = the identity on the first nx
        directions); the network's Jacobian is then intersected with its centred form (over
        ``wbox`` in whitened coordinates where given, see :meth:`map`)."""
        u_c = self.net(s)
        split = (
            tight and isinstance(u_c, Iv) and u_c.has_d and wbox is not None and frame is not None
            and isinstance(delta, Iv) and delta.has_d
            and self.net.act in ("sigmoid", "tanh", "identity") and SPLIT_JACOBIAN
        )  # fmt: skip
        if split:
            return self._step_split(s, u_c, delta, np.asarray(frame, float), wbox)
        if tight and isinstance(u_c, Iv) and u_c.has_d:
            n = self.nx
            if wbox is not None and frame is not None:  # du/dw over the w boxes themselves
                first = _first_layer(self, np.asarray(frame, float))
                J = tight_jacobian(self.net, wbox[0], wbox[1], first)
            else:
                J = tight_jacobian(self.net, s.lo, s.hi)
                if J is not None and frame is not None:  # d/dw = d/dz T
                    J = J.contract(np.asarray(frame, float), "bik,kj->bij", n)
            if J is not None:
                dl, dh = u_c.dl.copy(), u_c.dh.copy()
                dl[..., :n] = np.maximum(dl[..., :n], J.lo)
                dh[..., :n] = np.minimum(dh[..., :n], J.hi)
                u_c = Iv(u_c.lo, u_c.hi, dl, dh)
        if delta is not None:
            u_c = u_c + delta
        u = self._input(s, u_c)
        h = self.system.dt_c / self.substeps
        x = s
        for _ in range(self.substeps):
            x = rk4(x, u, self.system, h)
        return x

    def _step_split(self, s: Iv, u_c: Iv, delta: Iv, T: np.ndarray, wbox: Any) -> Iv:
        """:meth:`step` over whitened boxes with the network's Jacobian applied by
        :func:`.netjac.tight_product`: the loop is run with the network's output held (its
        derivative along the boxes' directions set to 0, so the result's derivative is the
        partial ``dF/ds T`` through the state, the linear feedback and the clip), its
        derivative along the perturbation directions ``delta`` is ``dF/du_c`` (``delta`` is
        added to ``u_c`` before the clip); the chain rule ``dF/dw = dF/ds T + dF/du_c du_c/dw``
        (a.e. along segments, the clip's derivative inside ``[0, 1]``) with the second
        product enclosed as one matrix over the hidden units."""
        n = self.nx
        nd = u_c.dl.shape[-1]
        dl, dh = u_c.dl.copy(), u_c.dh.copy()
        dl[..., :n] = 0.0
        dh[..., :n] = 0.0
        u = self._input(s, Iv(u_c.lo, u_c.hi, dl, dh) + delta)
        h = self.system.dt_c / self.substeps
        x = s
        for _ in range(self.substeps):
            x = rk4(x, u, self.system, h)
        S = Iv(x.dl[..., n:nd], x.dh[..., n:nd])  # dF/du_c over the box
        Ju = tight_product(self.net, wbox[0], wbox[1], _first_layer(self, T), S)
        Js = Iv(x.dl[..., :n], x.dh[..., :n]) + Ju
        ol, oh = x.dl.copy(), x.dh.copy()
        ol[..., :n], oh[..., :n] = Js.lo, Js.hi
        return Iv(x.lo, x.hi, ol, oh)

    def A_center(self) -> np.ndarray:
        """:meth:`A_cl`, computed once per closed loop (the second-order bound's ``A``)."""
        got = _A_CACHE.get(id(self))
        if got is None or got[0] is not self:
            got = (self, self.A_cl())
            _A_CACHE[id(self)] = got
        return got[1]

    def A_cl(self) -> np.ndarray:
        """The linearisation ``dF/ds`` at the centre ``s*`` (torch autograd, float64)."""
        import torch

        s = torch.as_tensor(self.c, dtype=torch.float64)
        J = torch.autograd.functional.jacobian(lambda x: self.step(x[None])[0], s)
        return J.numpy()


_A_CACHE: dict[int, tuple[ClosedLoop, np.ndarray]] = {}
_FIRST_CACHE: dict[tuple[int, bytes], tuple[ClosedLoop, Any]] = {}


def _first_layer(cl: ClosedLoop, T: np.ndarray) -> Any:
    """:func:`.netjac.first_layer` of the loop's network for ``s = s* + T w`` (cached)."""
    key = (id(cl), np.ascontiguousarray(T).tobytes())
    got = _FIRST_CACHE.get(key)
    if got is None or got[0] is not cl:
        got = (cl, first_layer(cl.net, T, cl.c))
        _FIRST_CACHE[key] = got
    return got[1]


def decrease_bounds(
    cl: ClosedLoop, P: np.ndarray, alpha: float, lo: np.ndarray, hi: np.ndarray, frame: Any = None
) -> dict[str, np.ndarray]:
    """Sound enclosures over boxes (B, nx) of ``g = V(F(s)) - (1-alpha) V(s)`` (upper) and of
    ``V(F(s))`` (upper): the least of the mean-value form ``g(m, 0) + [dg/d(s, delta)](box) .
    (box - m, delta)``, the second-order form (:func:`.taylor.second_order_upper`) and the
    linearised form (:func:`.taylor.linearised_upper`). With a
    ``frame`` (:class:`.frame.Frame`) the boxes are in ``w``, ``z = T w``. Also the gradient
    enclosure's magnitude per coordinate (the split heuristic)."""
    B, n = lo.shape
    nu = cl.nu
    tol = cl.tol
    T = None if frame is None else frame.T
    eye = np.eye(n + nu)
    # the box with gradient directions for the nx coordinates and the nu network perturbations
    X = Iv(
        lo, hi, np.broadcast_to(eye[:n], (B, n, n + nu)), np.broadcast_to(eye[:n], (B, n, n + nu))
    )
    Z = X if T is None else X @ T.T
    d0 = np.broadcast_to(eye[n:], (B, nu, n + nu))
    Dl = Iv(np.broadcast_to(-tol, (B, nu)), np.broadcast_to(tol, (B, nu)), d0, d0)
    F = cl.map(Z, Dl, tight=True, frame=T, wbox=None if T is None else (lo, hi))
    VF = quad(F, P)
    g = VF - quad(Z, P) * (1.0 - alpha)
    # the centre, as a point (exact float) with delta = 0, and the Jacobian there
    m = 0.5 * lo + 0.5 * hi
    em = np.broadcast_to(np.eye(n), (B, n, n))
    Zm = Iv(m, m, em, em)
    Zm = Zm if T is None else Zm @ T.T
    Fm = cl.map(Zm, None)
    VFm = quad(Iv(Fm.lo, Fm.hi), P)
    gm = VFm - quad(Iv(Zm.lo, Zm.hi), P) * (1.0 - alpha)
    dev_l = np.concatenate([lo - m, np.broadcast_to(-tol, (B, nu))], 1)
    dev_h = np.concatenate([hi - m, np.broadcast_to(tol, (B, nu))], 1)
    dev = Iv(np.nextafter(dev_l, -np.inf), np.nextafter(dev_h, np.inf))

    def mean_value(center: Iv, grad: Iv) -> Iv:
        t = Iv(grad.dl, grad.dh) * dev
        return center + _sum_last(t)

    gmv = mean_value(gm, g).intersect(Iv(g.lo, g.hi))
    vmv = mean_value(VFm, VF).intersect(Iv(VF.lo, VF.hi))
    r = np.maximum(dev.hi[:, :n], -dev.lo[:, :n])
    A = cl.A_center()
    g_hi = gmv.hi
    if T is None:
        v_lo, v_hi = v_bounds(lo, hi, P)
        A_in, P2 = A, None
    else:
        v_lo, v_hi = v_bounds_w(lo, hi, frame)
        A_in, P2 = A @ T, frame
    Jm = 0.5 * Fm.dl + 0.5 * Fm.dh  # dF/d(s or w) at m: any float matrix will do
    g2 = second_order_upper(P, alpha, m, r, Iv(Fm.lo, Fm.hi), Jm, Iv(F.dl, F.dh), dev, A_in, P2)
    g_hi = np.minimum(g_hi, g2)
    g3, vf3 = linearised_upper(
        P, alpha, lo, m, hi, v_lo, v_hi, Iv(Fm.lo, Fm.hi), Iv(F.dl, F.dh), dev, A_in, P2
    )
    g_hi = np.minimum(g_hi, g3)
    gmag = np.maximum(np.abs(g.dl[:, :n]), np.abs(g.dh[:, :n]))
    return {
        "g_lo": gmv.lo,
        "g_hi": g_hi,
        "vf_hi": np.minimum(vmv.hi, vf3),
        "g_center_lo": gm.lo,
        "gmag": gmag,
    }


__all__ = ["ClosedLoop", "Network", "decrease_bounds", "quad", "v_bounds"]
