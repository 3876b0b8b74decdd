"""The deployable exports (TorchScript, ONNX, C, numpy) compute the same controller.

Each case builds an untrained, seeded MLP with non-trivial normalisation (correlated outputs,
so the whitening matrix is not diagonal), exports it every way, compiles the C with the system
compiler (a missing compiler is a failure, not a skip) and compares on 1,000 states in the
ranges the quadrotor visits.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from pimpcs.deploy.c_export import export_c, load_c_controller
from pimpcs.deploy.c_latency import c_loop_latency
from pimpcs.deploy.export import export_all
from pimpcs.deploy.numpy_runtime import numpy_forward
from pimpcs.deploy.onnx_export import export_onnx
from pimpcs.learn.model import MLP, ModelSettings, export_torchscript
from pimpcs.util.ccompile import compile_c

N_STATES = 1000
STRICT = ("-Wall", "-Wextra", "-pedantic", "-Werror")


@dataclass(frozen=True)
class Case:
    st: ModelSettings
    n_in: int = 6
    n_out: int = 2
    gain: float = 1.0  # first-layer weight scale: > 1 drives activations into their tails
    seed: int = 0

    @property
    def id(self) -> str:
        s = self.st
        return f"{s.activation}-{s.hidden}x{s.depth}-{self.n_in}to{self.n_out}-g{self.gain:g}"


CASES = [
    Case(ModelSettings()),  # the paper's 6-10-10-10-2 sigmoid MLP
    Case(ModelSettings(activation="tanh", hidden=16, depth=2), seed=1),
    Case(ModelSettings(activation="relu", hidden=32, depth=4), seed=2),
    Case(ModelSettings(activation="elu", hidden=7, depth=1), seed=3),
    Case(ModelSettings(activation="softplus", hidden=12, depth=3), seed=4),
    # pre-activations beyond +-20: softplus's linear branch, sigmoid's negative branch
    Case(ModelSettings(activation="softplus", hidden=8, depth=2), gain=15.0, seed=5),
    Case(ModelSettings(activation="sigmoid", hidden=8, depth=2), gain=15.0, seed=6),
    # another system size: nothing may assume 6 states and 2 controls
    Case(ModelSettings(activation="tanh", hidden=5, depth=2), n_in=4, n_out=1, seed=7),
]


def states(rng: np.random.Generator, n: int, n_in: int) -> np.ndarray:
    """States scaled like real ones: x in [-4, 4], y in [0, 9], angles +-1, rates +-3."""
    if n_in == 6:  # [x, y, theta, xdot, ydot, thetadot]
        lo = np.array([-4.0, 0.0, -1.0, -3.0, -3.0, -3.0])
    else:  # e.g. a cart-pole [x, theta, xdot, thetadot]
        lo = np.array([-4.0, -1.0] + [-3.0] * (n_in - 2))
    hi = np.abs(lo)
    if n_in == 6:
        hi[1] = 9.0
    return rng.uniform(lo, hi, size=(n, n_in))


def build(case: Case) -> MLP:
    torch.manual_seed(case.seed)
    rng = np.random.default_rng(100 + case.seed)
    m = MLP(case.st, n_in=case.n_in, n_out=case.n_out).eval()
    with torch.no_grad():
        m.net[0].weight.mul_(case.gain)
    s = states(rng, 2000, case.n_in)
    mix = 0.6 * np.ones((case.n_out, case.n_out)) + np.diag(rng.uniform(0.1, 0.4, case.n_out))
    u = rng.normal(size=(2000, case.n_out)) @ mix + rng.uniform(-1, 1, case.n_out)
    m.set_normalization(s, u)
    return m


@dataclass
class Exported:
    case: Case
    model: MLP
    dir: Path
    s: np.ndarray  # (N_STATES, n_in) float64
    ts: np.ndarray  # TorchScript, float32
    ref64: np.ndarray  # float64 copy of the torch model


@pytest.fixture(scope="module", params=CASES, ids=[c.id for c in CASES])
def exported(request, tmp_path_factory) -> Exported:
    case: Case = request.param
    m = build(case)
    d = tmp_path_factory.mktemp(case.id)
    export_torchscript(m, str(d / "controller.pt"))
    export_onnx(m, d / "controller.onnx")
    export_c(m, d)
    compile_c(d / "controller.c", d / "controller.so", extra_flags=STRICT)
    s = states(np.random.default_rng(1000 + case.seed), N_STATES, case.n_in)
    ts = torch.jit.load(str(d / "controller.pt"))
    with torch.no_grad():
        out_ts = ts(torch.as_tensor(s, dtype=torch.float32)).numpy()
        ref64 = copy.deepcopy(m).double()(torch.as_tensor(s)).numpy()
    return Exported(case, m, d, s, out_ts, ref64)


def test_normalisation_is_nontrivial(exported):
    m, n_out = exported.model, exported.case.n_out
    assert not torch.allclose(m.s_std, torch.ones_like(m.s_std))
    if n_out > 1:
        off = m.u_scale - torch.diag(torch.diagonal(m.u_scale))
        assert off.abs().max() > 0.1  # whitening mixes the outputs


def test_tails_are_exercised(exported):
    """The gain cases reach the tails of the activations (softplus's linear branch above 20,
    sigmoid far below 0); the others stay in the central range, as a trained model does."""
    m = exported.model
    with torch.no_grad():
        z = (torch.as_tensor(exported.s, dtype=torch.float32) - m.s_mean) / m.s_std
        pre = m.net[0](z)
    if exported.case.gain > 1.0:
        assert pre.max() > 20 and pre.min() < -20
    else:
        assert pre.abs().max() < 20


def test_c_matches_torchscript(exported):
    e = exported
    c = load_c_controller(e.dir / "controller.so", e.case.n_in, e.case.n_out)
    out = c(e.s)
    assert out.shape == (N_STATES, e.case.n_out) and out.dtype == np.float64
    assert np.max(np.abs(out - e.ts)) <= 1e-5
    # the literals are exact and the arithmetic is double: equal to float64 torch to rounding
    assert np.max(np.abs(out - e.ref64)) <= 1e-12


def test_onnxruntime_matches_torchscript(exported):
    e = exported
    sess = ort.InferenceSession(str(e.dir / "controller.onnx"), providers=["CPUExecutionProvider"])
    (inp,), (outp,) = sess.get_inputs(), sess.get_outputs()
    assert (inp.name, outp.name) == ("s", "u_c")
    assert inp.type == "tensor(float)" and isinstance(inp.shape[0], str)  # dynamic batch
    assert inp.shape[1] == e.case.n_in and outp.shape[1] == e.case.n_out
    s32 = e.s.astype(np.float32)
    (out,) = sess.run(["u_c"], {"s": s32})
    assert out.shape == (N_STATES, e.case.n_out)
    assert np.max(np.abs(out - e.ts)) <= 1e-5
    (one,) = sess.run(["u_c"], {"s": s32[:1]})  # batch of one, as in the control loop
    assert np.max(np.abs(one - e.ts[:1])) <= 1e-5


def test_numpy_matches_float64_torch(exported):
    e = exported
    f = numpy_forward(e.model)
    out = f(e.s)
    assert out.shape == (N_STATES, e.case.n_out)
    assert np.max(np.abs(out - e.ref64)) <= 1e-10
    np.testing.assert_allclose(f(e.s[0]), out[0], rtol=0, atol=1e-12)  # one unbatched state


def test_header_declares_the_interface(exported):
    e = exported
    h = (e.dir / "controller.h").read_text()
    assert "void pimpcs_controller(const double *s, double *u_c);" in h.splitlines()
    assert re.search(rf"^#define PIMPCS_NX {e.case.n_in}\b", h, re.M)
    assert re.search(rf"^#define PIMPCS_NU {e.case.n_out}\b", h, re.M)


def test_c_source_is_dependency_free(exported):
    c = (exported.dir / "controller.c").read_text()
    assert "malloc" not in c
    for word in ("calloc", "realloc", "free(", "alloca"):
        assert word not in c
    assert re.findall(r"#include\s*<([^>]+)>", c) == ["math.h"]
    assert re.findall(r'#include\s*"([^"]+)"', c) == ["controller.h"]


def test_c_weights_are_exact_literals(exported):
    """Every ``static const double`` array parses back to the model's float64 values exactly."""
    m = exported.model
    c = (exported.dir / "controller.c").read_text()
    arrays = {
        name: np.array([float(v) for v in re.findall(r"[-+0-9.eE]+", body)])
        for name, body in re.findall(r"static const double (\w+)\[[^=]*= \{(.*?)\};", c, re.S)
    }
    want = {
        "S_MEAN": m.s_mean,
        "S_STD": m.s_std,
        "U_MEAN": m.u_mean,
        "U_SCALE": m.u_scale,
    }
    linears = [x for x in m.net if isinstance(x, torch.nn.Linear)]
    for i, lin in enumerate(linears):
        want[f"W{i}"], want[f"B{i}"] = lin.weight, lin.bias
    assert set(arrays) == set(want)
    for name, t in want.items():
        ref = t.detach().double().numpy().ravel()
        assert np.array_equal(arrays[name], ref), name


def test_other_system_size(tmp_path):
    """A 4-state, 1-control system exports and runs with the sizes read from the model."""
    case = Case(ModelSettings(activation="elu", hidden=6, depth=2), n_in=4, n_out=1, seed=11)
    m = build(case)
    paths = export_all(m, tmp_path)
    assert all(p.exists() for p in paths.values())
    h = paths["c_header"].read_text()
    assert "#define PIMPCS_NX 4" in h and "#define PIMPCS_NU 1" in h
    so = compile_c(paths["c_source"], tmp_path / "c.so", extra_flags=STRICT)
    s = states(np.random.default_rng(3), N_STATES, 4)
    with torch.no_grad():
        ts = torch.jit.load(str(paths["torchscript"]))(torch.as_tensor(s, dtype=torch.float32))
    out_c = load_c_controller(so, 4, 1)(s)
    sess = ort.InferenceSession(str(paths["onnx"]), providers=["CPUExecutionProvider"])
    (out_onnx,) = sess.run(["u_c"], {"s": s.astype(np.float32)})
    assert out_c.shape == out_onnx.shape == (N_STATES, 1)
    assert np.max(np.abs(out_c - ts.numpy())) <= 1e-5
    assert np.max(np.abs(out_onnx - ts.numpy())) <= 1e-5
    with pytest.raises(ValueError, match="4"):
        load_c_controller(so, 4, 1)(np.zeros((2, 6)))


def test_custom_function_name(tmp_path):
    m = build(Case(ModelSettings(hidden=4, depth=1)))
    h, c = export_c(m, tmp_path, name="quad_controller")
    assert "void quad_controller(const double *s, double *u_c);" in h.read_text().splitlines()
    assert "#define QUAD_NX 6" in h.read_text()
    f = load_c_controller(compile_c(c, tmp_path / "q.so", STRICT), 6, 2, name="quad_controller")
    s = states(np.random.default_rng(0), 10, 6)
    np.testing.assert_allclose(f(s), numpy_forward(m)(s), rtol=0, atol=1e-12)


def test_c_loop_latency_runs(tmp_path):
    _, c = export_c(build(CASES[0]), tmp_path)
    ns = c_loop_latency(c, 2000)
    assert np.isfinite(ns) and 0 < ns < 1e6


def test_unsupported_layers_are_refused(tmp_path):
    m = build(CASES[0])
    m.net[1] = torch.nn.GELU()
    with pytest.raises(ValueError, match="GELU"):
        export_c(m, tmp_path)
    with pytest.raises(ValueError, match="GELU"):
        numpy_forward(m)
    m = build(CASES[0])
    with torch.no_grad():
        m.net[0].weight[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        export_c(m, tmp_path)


def test_compile_errors_are_reported(tmp_path):
    bad = tmp_path / "bad.c"
    bad.write_text("this is not C\n")
    with pytest.raises(RuntimeError, match="failed"):
        compile_c(bad, tmp_path / "bad.so")


def test_runtime_latencies_cover_every_runtime_and_the_ratio_to_the_mpc() -> None:
    """Every deployable runtime is timed on single-state calls; the evaluation's ratio is the
    MPC's median step over the runtime's median call (no threshold: speed lives in benchmarks)."""
    from pimpcs.deploy.latency import RUNTIMES, runtime_latencies
    from pimpcs.evaluation.evaluate import runtime_metrics

    m = MLP(ModelSettings(hidden=8, depth=2), 6, 2).eval()
    s = np.random.default_rng(0).normal(size=(16, 6))
    lat = runtime_latencies(m, s, n_calls=50)
    assert set(lat) == set(RUNTIMES)
    assert all(np.isfinite(v) and v > 0 for v in lat.values())
    met = runtime_metrics(m, s, mpc_step_ms=2.0)
    for r in RUNTIMES:
        assert met[f"latency/{r}_vs_mpc"] == pytest.approx(2000.0 / met[f"latency/{r}_us"])
