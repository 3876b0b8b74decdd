"""The surrogate that carries the offset-free expert's disturbance estimate:
the augmented system ``(s, d)`` against the plant's own force model, the expert labelling an
augmented state, the observer behind a policy against the closed-form estimate, and the whole
run (``+experiment=offset_free_surrogate``) on tiny settings: D, training, the evaluation behind
the observer, the exports taking ``(s, d_hat)`` and ``system.json`` naming it; bad settings
refused before anything is written."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pimpcs.expert.estimation import ObservedPolicy
from pimpcs.expert.mpc import NMPC, MPCSettings
from pimpcs.systems.augmented import DisturbanceAugmented
from pimpcs.systems.base import rk4, saturate, total_input
from pimpcs.systems.planar_quadrotor import PlanarQuadrotor
from tests.cli import TINY, run_cli

QUAD = PlanarQuadrotor()
AUG = DisturbanceAugmented(base=QUAD, bound=(1.5, 5.0, 30.0))
OFFSET_FREE = MPCSettings(backend="interpreted", disturbance_model=True)
M, G = QUAD.m, QUAD.g


def test_the_augmented_model_is_the_plant_under_the_equivalent_force_in_every_backend():
    # d on (xdot, ydot) is the external force m d of the plant's own model; d stays constant
    import casadi as ca

    s = np.array([0.3, 1.0, 0.2, -0.4, 0.5, 0.3])
    u = np.array([2.2, 2.6])
    d = np.array([0.7, -0.3, 0.0])
    z = np.concatenate([s, d])
    zn = rk4(z, u, AUG, AUG.dt_c)
    ref = rk4(s, u, QUAD, QUAD.dt_c, w=M * d[:2])
    np.testing.assert_allclose(zn[:6], ref, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(zn[6:], d)
    # a disturbance on thetadot is a torque J d: theta'' grows by d, nothing else moves
    dz = AUG.f(np.concatenate([s, [0.0, 0.0, 4.0]]), u) - AUG.f(z * np.r_[np.ones(6), 0, 0, 0], u)
    np.testing.assert_allclose(dz, [0, 0, 0, 0, 0, 4.0, 0, 0, 0], atol=1e-12)
    # torch and CasADi: the same field
    ft = AUG.f(torch.tensor(z), torch.tensor(u)).numpy()
    sym = ca.SX.sym("z", 9)
    fc = np.asarray(ca.Function("f", [sym], [AUG.f(sym, ca.DM(u))])(z)).ravel()
    np.testing.assert_allclose(ft, AUG.f(z, u), atol=1e-12)
    np.testing.assert_allclose(fc, AUG.f(z, u), atol=1e-12)


def test_the_augmented_system_keeps_the_plants_constraints_and_frees_the_disturbance():
    assert AUG.nx == 9 and AUG.nu == 2
    assert AUG.state_names[6:] == ("d_xdot", "d_ydot", "d_thetadot")
    np.testing.assert_array_equal(AUG.state_lower[:6], QUAD.state_lower)
    assert np.all(np.isinf(AUG.state_lower[6:])) and np.all(np.isinf(AUG.state_upper[6:]))
    lo, hi = AUG.start_box
    assert lo[6:] == (-1.5, -5.0, -30.0) and hi[6:] == (1.5, 5.0, 30.0)
    np.testing.assert_array_equal(AUG.K[:, :6], QUAD.K)
    np.testing.assert_array_equal(AUG.K[:, 6:], 0.0)
    assert AUG.dt_c == QUAD.dt_c
    sysd = AUG.system_dict()
    assert sysd["nx"] == 9 and sysd["observer"]["inputs"] == ["d_xdot", "d_ydot", "d_thetadot"]
    assert sysd["base"]["model"] == "planar_quadrotor"
    with pytest.raises(ValueError, match=r"learner.disturbance_bound=\[1.0\].*3 positive"):
        DisturbanceAugmented(base=QUAD, bound=(1.0,))
    with pytest.raises(ValueError, match="disturbance_bound"):
        DisturbanceAugmented(base=QUAD, bound=(1.0, -1.0, 1.0))


def test_the_expert_on_an_augmented_state_holds_position_under_its_known_disturbance():
    # the augmented plant with a constant d: the expert, told d, settles at the pad with the
    # tilt of the closed form tan(theta) = -a / (g - b) for d = (a, b) ... here from the
    # force balance of the plant's ODE at rest: -sin(th) T/m + a = 0, cos(th) T/m - g + b = 0
    a, b = 0.8, -1.5
    z = np.array([1.0, 4.5, 0.0, 0.0, 0.0, 0.0, a, b, 0.0])
    mpc = NMPC(AUG, OFFSET_FREE)
    for _ in range(200):
        u_c = mpc(z[None])[0]
        u = saturate(total_input(z, u_c, AUG), AUG)
        z = rk4(z, u, AUG, AUG.dt_c)
    assert abs(z[0]) < 0.02, z  # no offset on the pad
    th = np.arctan2(a, G - b)
    assert abs(z[2] - th) < 2e-3, (z[2], th)
    assert np.allclose(z[6:], [a, b, 0.0])  # the model keeps d
    # the plain MPC (no disturbance model) settles beside the pad under the same force
    plain = NMPC(QUAD, MPCSettings(backend="interpreted"))
    x = np.array([1.0, 4.5, 0.0, 0.0, 0.0, 0.0])
    for _ in range(200):
        u = saturate(total_input(x, plain(x[None])[0], QUAD), QUAD)
        x = rk4(x, u, QUAD, QUAD.dt_c, w=M * np.array([a, b]))
    assert abs(x[0]) > 0.1, x
    with pytest.raises(ValueError, match="expert=offset_free"):
        NMPC(AUG, MPCSettings(backend="interpreted"))


def test_behind_the_observer_the_estimate_converges_to_the_force_and_the_vehicle_lands():
    # the expert on (s, d_hat) behind ObservedPolicy on the real plant under a steady force F:
    # d_hat -> F / m (closed form), and the vehicle ends on the pad, as the offset-free MPC does
    F = np.array([0.4, -0.6])
    mpc = NMPC(AUG, OFFSET_FREE)
    obs = ObservedPolicy(lambda z: mpc(z), AUG, OFFSET_FREE)
    y = np.array([[1.5, 5.0, 0.0, 0.0, 0.0, 0.0]])
    for _ in range(300):
        u_c = obs(y)
        u = saturate(total_input(y, u_c, QUAD), QUAD)
        for _ in range(10):  # the plant's substeps
            y = rk4(y, u, QUAD, QUAD.dt_c / 10, w=F[None])
    d_hat = obs.estimates[-1][0]
    np.testing.assert_allclose(d_hat[:2], F / M, atol=5e-3)
    assert abs(d_hat[2]) < 5e-3
    assert abs(y[0, 0]) < 0.05 and np.linalg.norm(y[0, 3:]) < 0.02, y
    assert len(obs.estimates) == 300 and np.allclose(obs.estimates[0], 0.0)
    obs.reset()
    assert obs.estimates == [] and obs._estimators == []


# ---- the whole run ------------------------------------------------------------------------------

RUN = ["+experiment=offset_free_surrogate", *TINY, "start_states.n=4", "tracking.experiment=t"]


def _artifacts(tmp_path: Path) -> Path:
    found = list(tmp_path.glob("mlartifacts/t/*/artifacts/controller/system.json"))
    assert len(found) == 1, found
    return found[0].parent


def test_the_run_trains_on_the_augmented_state_and_exports_take_the_estimate(tmp_path):
    import onnxruntime as ort

    p = run_cli(RUN, tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    ctrl = _artifacts(tmp_path)
    sysd = json.loads((ctrl / "system.json").read_text())
    assert sysd["nx"] == 9 and sysd["observer"]["inputs"] == ["d_xdot", "d_ydot", "d_thetadot"]
    sess = ort.InferenceSession(str(ctrl / "controller.onnx"))
    assert sess.get_inputs()[0].shape[1] == 9
    assert "#define PIMPCS_NX 9" in (ctrl / "controller.h").read_text()
    # the observer that makes d_hat, as C beside the controller, and its settings
    assert "pimpcs_observer_update" in (ctrl / "observer.h").read_text()
    assert (ctrl / "observer.c").is_file()
    assert sysd["observer"]["gain"] == 0.2 and sysd["observer"]["delay"] == 0
    ts = torch.jit.load(str(ctrl / "controller.pt"))
    z = np.random.default_rng(0).normal(size=(5, 9)).astype(np.float32)

    def run_ts(a):
        with torch.inference_mode():
            return ts(torch.as_tensor(a)).numpy()

    u_ts = run_ts(z)
    u_onnx = sess.run(None, {sess.get_inputs()[0].name: z})[0]
    np.testing.assert_allclose(u_onnx, u_ts, atol=1e-5)
    # the estimate matters to the network: another d, another correction
    z2 = z.copy()
    z2[:, 7] += 2.0
    assert np.abs(run_ts(z2) - u_ts).max() > 1e-4
    # the benchmark command runs the exported controller behind the observer
    out = tmp_path / "bench.json"
    b = run_cli([*RUN, f"controller_dir={ctrl}", f"out={out}"], tmp_path, "pimpcs.benchmark")
    assert b.returncode == 0, b.stderr[-3000:]
    res = json.loads(out.read_text())
    assert "heavy_30" in res["scenarios"] and res["scenarios"]["heavy_30"]["n_episodes"] == 3
    # ... and refuses it where the config has the plain state-feedback learner
    bad = [a for a in RUN if not a.startswith("+experiment")] + [
        "scenario=[planar_quadrotor/nominal]",
        "expert=offset_free",
    ]
    b = run_cli([*bad, f"controller_dir={ctrl}", f"out={tmp_path / 'b2.json'}"], tmp_path,
                "pimpcs.benchmark")  # fmt: skip
    assert b.returncode != 0
    assert "learner.inputs=disturbance" in b.stderr


@pytest.mark.parametrize(
    "args, words",
    [
        (["expert=nmpc"], ["learner.inputs=disturbance", "expert=offset_free"]),
        (["learner.disturbance_bound=null"], ["learner.disturbance_bound"]),
        (["learner.disturbance_bound=[1.0,2.0]"], ["learner.disturbance_bound=[1.0, 2.0]", "3"]),
        (["learner.inputs=estimate"], ["learner.inputs", "estimate", "disturbance"]),
        (["safety=filter"], ["safety=filter", "learner.inputs=disturbance"]),
        (["data=dart"], ["data.expert_starts=280", "learner.inputs=disturbance", "dagger"]),
    ],
)
def test_bad_learner_settings_are_named_before_anything_is_written(
    tmp_path, args, words, monkeypatch, capsys
):
    """The main command's entry point in this process (``sys.argv`` set, tests/refusals.py);
    the run above is the process end to end."""
    from pimpcs.cli.main import main
    from tests.refusals import run_hydra

    code, err = run_hydra(main, "pimpcs", [*RUN, *args], tmp_path, monkeypatch, capsys)
    assert code == 2, err[-2000:]
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    for w in words:
        assert w in line, line
    assert not (tmp_path / ".cache").exists() and not (tmp_path / "mlflow.db").exists()


def test_an_augmented_controllers_dataset_holds_the_disturbance_it_was_labelled_with():
    # D's rollouts on the augmented system: d constant along each trajectory, drawn in the box
    from pimpcs.expert.data import Dataset, generate_rollouts
    from pimpcs.simulation.simulate import SimSettings

    s0 = np.array([[1.0, 5.0, 0, 0, 0, 0, 0.5, -1.0, 10.0], [-1.0, 4.0, 0, 0, 0, 0, -1.0, 2.0, 0]])
    r = generate_rollouts(AUG, OFFSET_FREE, SimSettings(steps=40), s0, n_jobs=1)
    d = Dataset.from_rollouts(r)
    assert d.s.shape == (80, 9)
    for i in range(2):
        np.testing.assert_array_equal(d.s[d.traj == i, 6:], np.tile(s0[i, 6:], (40, 1)))
    assert r.solve_ok.all()
    # the labels are the offset-free MPC's at the known disturbance: one solve checked directly
    mpc = NMPC(QUAD, replace(OFFSET_FREE))
    mpc.estimator.set_disturbance(s0[0, 6:])
    u_c, st = mpc.solve(s0[0, :6])
    assert st.success
    np.testing.assert_allclose(d.u_c[0], u_c, atol=1e-6)


def test_a_dagger_round_labels_the_learners_estimate_with_the_expert_told_it(tmp_path):
    # the round's learner (here the stabilizer alone, u_c = 0) flies the heavy plant behind
    # the observer; each added tuple is (s, d_hat) of a visited period, labelled by the
    # expert's solve with d_hat as the known disturbance, its successor the augmented model's
    from pimpcs.expert.data import Dataset, generate_rollouts
    from pimpcs.learn.aggregate import DataSettings, aggregate
    from pimpcs.simulation.scenarios import Scenario
    from pimpcs.simulation.simulate import SimSettings
    from pimpcs.util.cache import ArtifactCache
    from tests.reference import plant_step_numpy

    sim = SimSettings(steps=30)
    s0 = np.array([[1.0, 5.0, 0, 0, 0, 0, 0.0, 0.0, 0.0]])
    d0 = Dataset.from_rollouts(generate_rollouts(AUG, OFFSET_FREE, sim, s0, n_jobs=1))
    sc = Scenario(name="heavy", param_scale={"m": (1.3, 1.3)}, seed=5)
    ds = DataSettings(scenarios=("heavy",), rounds=1, starts_per_round=2, stride=3)

    def fit_policy(data, epochs):
        assert data.s.shape[1] == 9  # the round's learner trains on (s, d)
        return lambda z: np.zeros((len(z), 2))

    d, recs = aggregate(
        ArtifactCache(tmp_path), d0, "k", QUAD, OFFSET_FREE, sim, ds, (sc,), {"t": 1},
        fit_policy, n_jobs=1, learner=AUG,
    )  # fmt: skip
    added = slice(len(d0), len(d))
    s, u, sp = d.s[added], d.u_c[added], d.s_plus[added]
    assert recs[-1]["added"] == len(s) > 0 and s.shape[1] == 9
    # a 30% heavier vehicle: the observer's estimate of y'' is negative and grows along the
    # episode (towards g (1/1.3 - 1) = -2.26 m/s^2 at hover)
    first = d.traj[added] == d.traj[added][0]
    dz = s[first, 7]
    assert dz[0] <= 0 and dz[-1] < -0.5 and np.all(np.diff(dz) <= 1e-9), dz
    # the successor: the augmented model (d kept) under the label
    np.testing.assert_allclose(sp, plant_step_numpy(s, u, AUG, sim.substeps)[0], atol=1e-9)
    np.testing.assert_array_equal(sp[:, 6:], s[:, 6:])
    # the label at one visited state: the offset-free MPC's solve with d_hat known
    i = int(np.flatnonzero(first)[-1])
    mpc = NMPC(QUAD, OFFSET_FREE)
    mpc.estimator.set_disturbance(s[i, 6:])
    direct, st = mpc.solve(s[i, :6])
    assert st.success
    np.testing.assert_allclose(u[i], direct, atol=2e-3)  # the label was warm-started
    with pytest.raises(ValueError, match="data.expert_starts=2"):
        aggregate(
            ArtifactCache(tmp_path), d0, "k", QUAD, OFFSET_FREE, sim,
            replace(ds, expert_starts=2), (sc,), {"t": 1}, fit_policy, n_jobs=1, learner=AUG,
        )  # fmt: skip


def test_the_exported_filter_check_takes_the_state_and_the_estimate(tmp_path):
    # the safety filter's C check of a surrogate on (s, d): the augmented model is its plant,
    # so the check unrolls F(s, u, d_hat) over the horizon; its verdicts equal the Python
    # filter's and the module doc's tests recomputed with the numpy augmented model
    from pimpcs.deploy.export import export_all
    from pimpcs.deploy.filter_check import check_settings
    from pimpcs.deploy.filter_export import load_c_filter
    from pimpcs.evaluation.evaluate import SurrogatePolicy
    from pimpcs.evaluation.safety import SafetyFilter, SafetySettings
    from pimpcs.util.ccompile import compile_c
    from tests.test_filter_export import FLAGS, _mlp, _quad_states, _reference_flags

    P = np.zeros((9, 9))
    P[:6, :6] = np.diag(np.linspace(1.0, 2.0, 6))
    P[6:, 6:] = 1e-3 * np.eye(3)
    model = _mlp(9, 2, push=-0.5)
    st = SafetySettings(kind="filter", horizon=10, state_margin=0.05)
    paths = export_all(model, tmp_path, AUG, P=P, safety=st)
    compile_c(paths["filter_source"], tmp_path / "filter_check.so", FLAGS)
    check = load_c_filter(tmp_path / "filter_check.so", 9, 2)
    rng = np.random.default_rng(3)
    y = np.hstack([_quad_states(300), rng.uniform(-1, 1, (300, 3)) * np.array(AUG.bound)])
    u, ok, flags = check(y)
    policy = SurrogatePolicy(model)
    prop = policy(y)
    assert 0 < ok.sum() < len(ok)
    filt = SafetyFilter(policy, AUG, OFFSET_FREE, P, st, compiled=False)
    np.testing.assert_array_equal(ok, filt.check(y, prop))
    kw = check_settings(st, P, AUG)
    np.testing.assert_array_equal(flags, _reference_flags(y, prop, policy, AUG, P, kw))
    # the disturbance changes the verdict somewhere: the same states with d_hat = 0
    y0 = y.copy()
    y0[:, 6:] = 0.0
    assert (check(y0)[1] != ok).any()
    sysd = json.loads((tmp_path / "system.json").read_text())
    assert sysd["safety_filter"] and sysd["observer"]["inputs"][0] == "d_xdot"


def test_the_exported_observer_in_c_gives_the_estimators_estimates(tmp_path):
    # observer.c, compiled as plain C99, fed the measurements and inputs of a closed loop under
    # a steady force: the same d_hat as the Python Estimator at every period, converging to F/m
    import ctypes

    from pimpcs.deploy.observer_export import export_observer_c
    from pimpcs.expert.estimation import Estimator
    from pimpcs.util.ccompile import build

    _, c = export_observer_c(AUG, OFFSET_FREE, tmp_path)
    so = tmp_path / "observer.so"
    build([str(c)], so, ("-std=c99", "-pedantic", "-Wall", "-Werror", "-O2", "-shared", "-fPIC"))
    lib = ctypes.CDLL(str(so))
    dp = ctypes.POINTER(ctypes.c_double)

    def ptr(a):
        return a.ctypes.data_as(dp)

    est = Estimator(QUAD, OFFSET_FREE, targets=False)
    F = np.array([0.4, -0.6])
    y = np.array([1.5, 5.0, 0.1, 0.0, 0.0, 0.0])
    d_c = np.zeros(3)
    y_prev = u_prev = None
    for k in range(120):
        est.state(y)
        if y_prev is not None:
            assert lib.pimpcs_observer_update(ptr(y), ptr(y_prev), ptr(u_prev), ptr(d_c)) == 0
        np.testing.assert_allclose(d_c, est.d_hat, rtol=1e-9, atol=1e-12)
        u = saturate(total_input(y, np.array([0.02 * np.sin(k), 0.0]), QUAD), QUAD)
        est.record(u)
        y_prev, u_prev = y.copy(), u.copy()
        for _ in range(10):
            y = rk4(y, u, QUAD, QUAD.dt_c / 10, w=F)
    np.testing.assert_allclose(d_c[:2], F / M, atol=5e-3)
    # the model step: the plant under the equivalent force, one period
    s_next = np.zeros(6)
    d = np.array([0.7, -0.3, 0.0])
    assert lib.pimpcs_model_step(ptr(y), ptr(u), ptr(d), ptr(s_next)) == 0
    np.testing.assert_allclose(s_next, rk4(y, u, QUAD, QUAD.dt_c, w=M * d[:2]), atol=1e-12)
