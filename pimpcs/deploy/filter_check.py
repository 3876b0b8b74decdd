"""The safety filter's check as one compiled function.

:class:`CompiledCheck` builds, from the system's ``f`` (the CasADi backend of the one vector
field) and the MLP's float64 weights (written with CasADi ops), one CasADi ``Function``
``y -> [u_c; input_ok; decrease_ok; state_ok]``: the network's proposal at ``y``, then the
nominal plant under the network in closed loop unrolled over the check's ``horizon`` (the
simulator's own :func:`~pimpcs.simulation.simulate._plant` with the check's RK4 ``substeps``),
and the three tests of :class:`~pimpcs.evaluation.safety.SafetyFilter` in the same order and with
the same constants as its Python check (kept as the reference, ``SafetyFilter.check``).

The function is generated as C and built by the system compiler once per process and
(system, weights, settings) (``-O2 -ffp-contract=off``: the virtual machine's operations in
the same order); without a compiler, or if the build fails, it runs in CasADi's virtual
machine (logged once). Batches of ``B > 1`` episodes use ``Function.map(B)`` of it: one call
per control step either way.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
from typing import Any

import casadi as ca
import numpy as np
import torch

from pimpcs.deploy.weights import _Activation, _weights
from pimpcs.learn.lyapunov import V
from pimpcs.learn.model import ACTIVATIONS, MLP, ModelSettings
from pimpcs.simulation.simulate import _plant
from pimpcs.systems.base import System, constraint_values, quadratic_form, total_input
from pimpcs.util.ccompile import SHARED_FLAGS, cached_library

log = logging.getLogger(__name__)


def default_goal_v(P: np.ndarray, system: System) -> float:
    """The largest ``V`` over the goal box's corners at rest (``V`` is convex)."""
    return float(V(system.goal_corners(), P).max())


def check_settings(safety: Any, P: np.ndarray, system: System) -> dict[str, float | int]:
    """The constants of the check from the filter's settings ``safety``
    (:class:`~pimpcs.evaluation.safety.SafetySettings`; ``goal_v`` resolved): the keywords of
    :class:`CompiledCheck` and of the C export's check
    (:func:`pimpcs.deploy.filter_export.export_filter_c`)."""
    goal_v = (
        default_goal_v(np.asarray(P), system) if safety.goal_v is None else float(safety.goal_v)
    )
    return {
        "horizon": int(safety.horizon),
        "substeps": int(safety.substeps),
        "margin": float(safety.margin),
        "goal_v": goal_v,
        "state_margin": float(safety.state_margin),
        "input_tol": float(safety.input_tol),
    }


_NO_CC: list[str] = []  # why the build failed, once: the virtual machine from then on


def _act(a: _Activation, x: Any) -> Any:
    """The activation with CasADi ops, branch for branch as the numpy / C exports."""
    if a.kind == "sigmoid":
        return 1.0 / (1.0 + ca.exp(-x))
    if a.kind == "tanh":
        return ca.tanh(x)
    if a.kind == "relu":
        return ca.fmax(x, 0.0)
    if a.kind == "elu":
        return ca.if_else(x > 0, x, a.alpha * (ca.exp(ca.fmin(x, 0.0)) - 1.0))
    if a.kind == "softplus":
        bx = x * a.beta
        return ca.if_else(
            bx > a.threshold, x, ca.log(1.0 + ca.exp(ca.fmin(bx, a.threshold))) / a.beta
        )
    raise ValueError(f"unknown activation {a.kind!r}")


def mlp_casadi(model: Any, s: Any) -> Any:
    """``model``'s forward pass (a :class:`pimpcs.learn.model.MLP`) on a CasADi column ``s``."""
    w = _weights(model)
    z = (s - ca.DM(w.s_mean)) / ca.DM(w.s_std)
    for i, (W, b) in enumerate(w.layers):
        z = ca.mtimes(ca.DM(W), z) + ca.DM(b)
        if i < len(w.acts):
            z = _act(w.acts[i], z)
    return ca.mtimes(ca.DM(w.u_scale), z) + ca.DM(w.u_mean)


def check_function(
    model: Any,
    system: System,
    P: np.ndarray,
    *,
    horizon: int,
    substeps: int,
    margin: float,
    goal_v: float,
    state_margin: float,
    input_tol: float,
    name: str = "pimpcs_filter_check",
) -> ca.Function:
    """``y (nx) -> out (nu + 3)``: the proposal ``u_c`` and the flags (1.0 / 0.0) of the input,
    decrease and state tests (see :meth:`pimpcs.evaluation.safety.SafetyFilter.check`); ``name``
    is the Function's (and its generated C function's) name."""
    y = ca.SX.sym("y", system.nx)
    plant = _plant(system, substeps)
    net = ca.Function("net", [y], [mlp_casadi(model, y)])
    u_c = net(y)
    u = total_input(y, u_c, system)
    span = system.u_upper - system.u_lower
    tol = np.where(np.isfinite(span), input_tol * np.nan_to_num(span, posinf=0.0), 0.0)
    ok_in = ca.SX(1.0)
    for j in range(system.nu):
        if np.isfinite(system.u_lower[j]):
            ok_in = ca.logic_and(ok_in, u[j] >= float(system.u_lower[j] - tol[j]))
        if np.isfinite(system.u_upper[j]):
            ok_in = ca.logic_and(ok_in, u[j] <= float(system.u_upper[j] + tol[j]))
    Pd = ca.DM(np.asarray(P, dtype=float))
    s1, _ = plant(y, u_c)
    v0, v1 = quadratic_form(y, Pd), quadratic_form(s1, Pd)
    ok_dec = ca.logic_or(v1 <= (1.0 - margin) * v0, v0 <= goal_v)
    ok_st = ca.SX(1.0)
    s = s1
    for k in range(horizon):
        g = constraint_values(s, system)
        if g.shape[0] == 0 and state_margin > 0:  # no state constraints: violation() is 0
            ok_st = ca.SX(0.0)
        for i in range(g.shape[0]):
            ok_st = ca.logic_and(ok_st, g[i] <= -state_margin)
        if k + 1 < horizon:
            s, _ = plant(s, net(s))
    return ca.Function(name, [y], [ca.vertcat(u_c, ok_in, ok_dec, ok_st)])


class _CKernel:
    """The generated C of an SX ``Function`` with one input and one output, called through
    ctypes on preallocated buffers (a CasADi ``external`` called from Python costs ~10x the
    function's own evaluation here)."""

    def __init__(self, so: str, F: ca.Function) -> None:
        self._lib = ctypes.CDLL(so)  # kept alive with the function pointer
        self._fn = getattr(self._lib, F.name())
        dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_longlong)
        self._fn.argtypes = [ctypes.POINTER(dp), ctypes.POINTER(dp), ip, dp, ctypes.c_int]
        self._fn.restype = ctypes.c_int
        self.x = np.zeros(F.nnz_in(0))
        self.out = np.zeros(F.nnz_out(0))
        self._w = np.zeros(max(F.sz_w(), 1))
        self._iw = np.zeros(max(F.sz_iw(), 1), dtype=np.int64)
        self._arg = (dp * max(F.sz_arg(), 1))()
        self._res = (dp * max(F.sz_res(), 1))()
        self._arg[0] = self.x.ctypes.data_as(dp)
        self._res[0] = self.out.ctypes.data_as(dp)
        self._args = (
            self._arg,
            self._res,
            self._iw.ctypes.data_as(ip),
            self._w.ctypes.data_as(dp),
            0,
        )

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.x[:] = x
        if self._fn(*self._args):
            raise RuntimeError("the compiled filter check failed")
        return self.out


_BUILT: dict[str, tuple[ca.Function, _CKernel]] = {}


def _built(key: str, F: ca.Function) -> tuple[ca.Function, _CKernel | None]:
    """``F`` as generated C, built once per process and ``key`` (the sha256 of ``F``): a CasADi
    external (for ``map``) and the ctypes kernel (single rows); ``(F, None)`` without a
    compiler."""
    if key in _BUILT:
        return _BUILT[key]
    if _NO_CC:
        return F, None
    try:
        cg = ca.CodeGenerator(
            f"{F.name()}.c", {"with_header": False, "casadi_int": "long long int"}
        )
        cg.add(F)
        src = cg.dump()
        so = cached_library(
            src,
            F.name(),
            (*SHARED_FLAGS, "-ffp-contract=off"),
            cache_root=None,
            group="filter-check",
            key={"key": key},
        )
        _BUILT[key] = ca.external(F.name(), str(so)), _CKernel(str(so), F)
        return _BUILT[key]
    except (RuntimeError, OSError, AttributeError) as e:
        _NO_CC.append(str(e))
        log.warning("safety filter: no compiled check (%s); CasADi's virtual machine instead", e)
        return F, None


class CompiledCheck:
    """Call with states ``y`` (B, nx): ``(u_c (B, nu), ok (B,), flags (B, 3))``; the network's
    proposal and the check's verdict (``flags``: input, decrease, state tests) in one call
    (for ``B = 1`` the generated C through ctypes, else its CasADi ``map(B)``)."""

    def __init__(self, model: Any, system: System, P: np.ndarray, **settings: Any) -> None:
        self.system = system
        F = check_function(model, system, P, **settings)
        key = hashlib.sha256(F.serialize().encode()).hexdigest()
        # kernel: one state (nx,) -> ``[*u_c, input_ok, decrease_ok, state_ok]`` in the
        # kernel's buffer (overwritten by the next call), the fast path of a single episode;
        # None without a compiler
        self.F, self.kernel = _built(key, F)
        self.compiled = self.kernel is not None
        self._maps: dict[int, ca.Function] = {1: self.F}

    def __call__(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        y = np.atleast_2d(np.asarray(y, dtype=float))
        B, nu = len(y), self.system.nu
        if B == 1 and self.kernel is not None:
            out = self.kernel(y[0])[None, :]
        else:
            Fm = self._maps.get(B)
            if Fm is None:
                Fm = self._maps[B] = self.F.map(B)
            out = np.asarray(Fm(y.T)).reshape(nu + 3, B).T
        flags = out[:, nu:] > 0.5
        return out[:, :nu].copy(), flags.all(1), flags


def network_of(policy: Any) -> Any:
    """The :class:`pimpcs.learn.model.MLP` behind a policy (``policy.model``, or the policy
    itself; a TorchScript export of one is rebuilt from its weights and checked against it), or
    ``None`` where there is none to compile (any other callable)."""
    for m in (policy, getattr(policy, "model", None)):
        if isinstance(m, MLP):
            return m
        if m is not None and type(m).__module__.startswith("torch.jit"):
            return _from_torchscript(m)
    return None


def _from_torchscript(scripted: Any) -> Any:
    """An :class:`~pimpcs.learn.model.MLP` with ``scripted``'s weights where ``scripted`` is the
    TorchScript export of one (same layers, same outputs on test states), else ``None``."""
    try:
        sd = {k: v.detach() for k, v in scripted.state_dict().items()}
        kids = [c.original_name for c in scripted.net.children()]
        lin = [k for k in range(0, len(kids), 2)]
        acts = {kids[k] for k in range(1, len(kids), 2)}
        names = {cls.__name__: key for key, cls in ACTIVATIONS.items()}
        if len(acts) != 1 or acts - set(names) or any(kids[k] != "Linear" for k in lin):
            return None
        widths = [sd[f"net.{k}.weight"].shape[0] for k in lin]
        n_in, n_out = sd["net.0.weight"].shape[1], widths[-1]
        hidden = set(widths[:-1])
        if len(hidden) != 1:
            return None
        model_settings = ModelSettings(
            hidden=hidden.pop(), depth=len(lin) - 1, activation=names[acts.pop()]
        )
        m = MLP(model_settings, n_in, n_out).to(sd["net.0.weight"].dtype)
        m.load_state_dict(sd, strict=True)
        m = m.double().eval()
        x = torch.as_tensor(np.random.default_rng(0).normal(size=(16, n_in)) * 2)
        with torch.inference_mode():
            want = scripted(x.to(sd["net.0.weight"].dtype)).double()
            if not torch.allclose(m(x), want, rtol=1e-4, atol=1e-5):
                return None
        return m
    except (AttributeError, KeyError, RuntimeError, ValueError, TypeError):
        return None
