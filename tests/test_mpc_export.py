"""The expert's MPC exported as C, the safety filter's fallback:
``mpc_expert.c`` (CasADi's generated solver, ``generate_source``'s file) + ``mpc_fallback.c`` /
``.h`` (the API).

The export is compiled with the system compiler (a missing compiler is a failure, not a skip),
called through ctypes and compared with ``NMPC(backend="interpreted")``: CasADi's own virtual
machine running the same ``sqpmethod`` + ``qrqp`` on the same NLP, the independent reference,
along closed-loop rollouts (both warm-started along them, both cold again after a failed solve,
as the safety filter runs its MPC), from cold starts, at infeasible states and with
``max_iter=1``; a plain C99 ``main`` that includes ``controller.h``, ``filter_check.h`` and
``mpc_fallback.h`` and links all four C files runs the filtered loop on states of a filtered
closed loop and gives what :class:`~pimpcs.evaluation.safety.SafetyFilter` gives.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import replace

import numpy as np
import pytest

from pimpcs.deploy.export import export_all
from pimpcs.deploy.mpc_export import (
    BUILD,
    CMPC,
    FILES,
    MPCCNames,
    export_mpc_c,
    fallback_settings,
    mpc_manifest,
)
from pimpcs.evaluation.evaluate import SurrogatePolicy
from pimpcs.evaluation.safety import SafetyFilter, SafetySettings
from pimpcs.expert import NMPC, MPCSettings
from pimpcs.expert.mpc import _compiled
from pimpcs.systems.cartpole import CartPole
from pimpcs.util.ccompile import build
from tests.reference import plant_step_numpy

PLAIN_C99 = ("-std=c99", "-pedantic", "-Wall", "-Werror", "-O2")
OBJECT = ("-std=c99", "-O2", "-fPIC", "-c")  # mpc_expert.c: compiled once per export
SHARED = (*PLAIN_C99, "-shared", "-fPIC")
ATOL = 1e-9  # same algorithm, same NLP, same warm starts: the same iterates up to rounding

# per system: closed-loop starts, states whose NLP is infeasible (every solve fails), the
# filtered loop's start, the box of the cold starts
CASES = {
    "quad": dict(
        starts=[[2.0, 6.0, 0.3, 0.0, 0.0, 0.0], [-2.5, 3.5, -0.2, 0.5, -0.5, 0.0]],
        bad=[[0.0, 0.3, 0.0, 0.0, -5.0, 0.0], [0.0, 0.2, 0.0, 0.0, -6.0, 0.0]],  # falling
        loop=[-2.5, 3.5, -0.2, 0.5, -0.5, 0.0],  # the filtered loop: network and MPC alternate
        low=[-4, 0.5, -0.8, -3, -3, -2],
        high=[4, 9, 0.8, 3, 3, 2],
    ),
    "cartpole": dict(
        starts=[[0.5, 0.0, 0.4, 0.0], [-0.6, 0.3, -0.3, 0.0]],
        bad=[[1.05, -0.17, -0.12, -2.12], [-1.12, -0.33, -0.04, 2.1]],  # past the rail's end
        loop=[0.5, 0.0, 0.4, 0.0],
        low=[-0.8, -0.4, -1, -1],
        high=[0.8, 0.4, 1, 1],
    ),
}


def _compile(d, st_system, st):
    """Export the MPC of ``st`` into ``d``; (mpc_expert.o, the shared library of both files)."""
    export_mpc_c(st_system, st, d)
    obj = build([d / "mpc_expert.c"], d / "mpc_expert.o", OBJECT)
    so = build([d / "mpc_fallback.c", obj], d / "mpc.so", SHARED)
    return obj, so


def _reference(system, st):
    return NMPC(system, replace(st, backend="interpreted", fallback=None))


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def mpc(request, params, tmp_path_factory):
    system = params if request.param == "quad" else CartPole()
    st = MPCSettings()
    d = tmp_path_factory.mktemp(f"mpc-{request.param}")
    obj, so = _compile(d, system, st)
    sizes = mpc_manifest(system, st)["sizes"]
    c = CMPC(so, system.nx, system.nu, sizes["nw"])
    case = CASES[request.param]
    return dict(
        name=request.param,
        system=system,
        st=st,
        dir=d,
        obj=obj,
        so=so,
        sizes=sizes,
        c=c,
        ref=_reference(system, st),
        **{k: np.array(v, dtype=float) for k, v in case.items()},
    )


def test_along_a_closed_loop_the_c_mpc_is_the_interpreted_mpc(mpc):
    """Warm-started along the interpreted MPC's closed loop: the same success flags, the same
    corrections, plans and iteration counts (a wrong shift or multiplier reuse would change
    the iterates and their count)."""
    system, c, ref = mpc["system"], mpc["c"], mpc["ref"]
    oks, n = [], 0
    for x in mpc["starts"]:
        c.reset()
        ref.reset()
        for _ in range(40):
            u, stats = ref.solve(x)
            ok, u_c = c.solve(x)
            assert ok == stats.success
            assert c.state.iterations == stats.iterations
            if ok:
                np.testing.assert_allclose(u_c, u, rtol=0, atol=ATOL)
                np.testing.assert_allclose(c.plan, ref.warm_state()[0], rtol=0, atol=ATOL)
                assert c.state.pr_inf < 1e-6 and c.state.du_inf < 1e-6
                assert c.state.warm == 1 and c.state.rule_plan == 0
            else:  # the filter's MPC: a failed plan never warm-starts the next solve
                ref.reset()
            oks.append(ok)
            n += int(ok and c.state.iterations > 0)
            x = plant_step_numpy(x[None], u[None], system, 10)[0][0]
    assert np.mean(oks) > 0.9 and n > 0


def test_from_cold_starts_the_c_mpc_is_the_interpreted_mpc(mpc):
    system, c, ref = mpc["system"], mpc["c"], mpc["ref"]
    rng = np.random.default_rng(3)
    ys = np.vstack([rng.uniform(mpc["low"], mpc["high"], (30, system.nx)), mpc["bad"]])
    oks = []
    for y in ys:
        c.reset()
        ref.reset()
        u, stats = ref.solve(y)
        ok, u_c = c.solve(y)
        assert ok == stats.success, y
        assert c.state.iterations == stats.iterations
        if ok:
            np.testing.assert_allclose(u_c, u, rtol=0, atol=ATOL)
        else:  # cold: no previous plan, the rule's safe default
            np.testing.assert_array_equal(u_c, 0.0)
            assert c.rule() == (False, pytest.approx(np.zeros(system.nu)))
            assert c.state.warm == 0 and c.state.rule_plan == 0
        oks.append(ok)
    assert 0 < sum(oks) < len(oks)  # converged and failed solves both met


def test_a_failed_solve_applies_the_previous_plans_next_correction(mpc):
    """The filter's rule (``SafetyFilter._fallback``): after a converged solve, a failed one
    gives the plan's correction for this period; a second failure in a row (cold) gives 0; the
    next converged solve is cold, as the reference's."""
    c, ref = mpc["c"], mpc["ref"]
    start, (bad1, bad2) = mpc["starts"][0], mpc["bad"]
    c.reset()
    ref.reset()
    u, stats = ref.solve(start)
    ok, u_c = c.solve(start)
    assert ok and stats.success
    plan = ref.warm_state()[0]
    ok1, u1 = c.solve(bad1)
    assert not ok1 and not ref.solve(bad1)[1].success
    want = ref.planned_correction(plan, 1)  # v_1 - u_e - K x_1 of the last converged plan
    np.testing.assert_allclose(u1, want, rtol=0, atol=ATOL)
    assert (c.state.warm, c.state.rule_plan) == (0, 1)
    got = c.rule()
    assert got[0] is True
    np.testing.assert_allclose(got[1], want, rtol=0, atol=ATOL)
    np.testing.assert_allclose(c.plan, plan, rtol=0, atol=ATOL)  # the failed plan not kept
    ref.reset()
    ok2, u2 = c.solve(bad2)
    assert not ok2 and not ref.solve(bad2)[1].success
    np.testing.assert_array_equal(u2, 0.0)
    assert (c.state.warm, c.state.rule_plan) == (0, 0)
    ref.reset()
    u3, s3 = ref.solve(start)
    ok3, u_c3 = c.solve(start)
    assert ok3 and s3.success and c.state.iterations == s3.iterations
    np.testing.assert_allclose(u_c3, u3, rtol=0, atol=ATOL)
    np.testing.assert_allclose(u_c3, u_c, rtol=0, atol=ATOL)  # the first solve, cold too


def test_a_state_that_is_not_finite_fails_at_once(mpc):
    c, nx = mpc["c"], mpc["system"].nx
    c.reset()
    assert c.solve(mpc["starts"][0])[0]
    y = np.full(nx, np.nan)
    ok, u_c = c.solve(y)
    assert not ok and c.state.iterations == -1 and np.isinf(c.state.pr_inf)
    assert c.state.rule_plan == 1 and np.all(np.isfinite(u_c))  # the plan's next correction
    ok, u_c = c.solve(np.r_[np.inf, np.zeros(nx - 1)])
    assert not ok and c.state.rule_plan == 0
    np.testing.assert_array_equal(u_c, 0.0)


def test_max_iter_1_from_a_far_state_fails(params, tmp_path):
    st = MPCSettings(max_iter=1)
    _, so = _compile(tmp_path, params, st)
    assert "#define PIMPCS_MPC_MAX_ITER 1 " in (tmp_path / "mpc_fallback.h").read_text()
    nw = mpc_manifest(params, st)["sizes"]["nw"]
    c, ref = CMPC(so, 6, 2, nw), _reference(params, st)
    far = np.array([2.5, 6.5, 0.5, 2.0, -2.0, 1.0])
    _, stats = ref.solve(far)
    ok, u_c = c.solve(far)
    assert not ok and not stats.success
    assert c.state.iterations == 1 == stats.iterations
    assert max(c.state.pr_inf, c.state.du_inf) >= 1e-6
    np.testing.assert_array_equal(u_c, 0.0)  # cold: the safe default


def test_the_exported_files_and_settings(mpc):
    d, system, st, sz = mpc["dir"], mpc["system"], mpc["st"], mpc["sizes"]
    # mpc_expert.c is generate_source's output for the fallback settings, as it is
    fb = fallback_settings(system, st)
    assert (fb.solver, fb.fallback) == ("sqpmethod", None)
    assert (d / "mpc_expert.c").read_text() == _compiled(system, fb)[-1]
    h = (d / "mpc_fallback.h").read_text()
    N, nx, nu = st.horizon, system.nx, system.nu
    assert sz == {"nx": nx, "nu": nu, "horizon": N, "nw": N * (nx + nu) + nx, "ng": N * nx}
    for key, v in (("NX", nx), ("NU", nu), ("HORIZON", N), ("NW", sz["nw"]), ("NG", sz["ng"])):
        assert f"#define PIMPCS_MPC_{key} {v} " in h
    man = mpc_manifest(system, st)
    for decl in (man["api"]["reset"], man["api"]["solve"], man["api"]["rule"]):
        assert decl + ";" in h
    assert man["files"] == list(FILES) and man["build"] == BUILD
    assert man["settings"]["q"] == list(st.for_system(system).q)
    assert man["success"] == {"pr_inf_below": 1e-6, "du_inf_below": 1e-6}


def test_a_custom_c_name_names_the_api(mpc, tmp_path):
    n = MPCCNames.of("quad_controller")
    assert (n.state, n.reset, n.solve, n.rule, n.macro) == (
        "quad_mpc_state",
        "quad_mpc_reset",
        "quad_mpc_solve",
        "quad_mpc_rule",
        "QUAD_MPC",
    )
    system = mpc["system"]
    export_mpc_c(system, mpc["st"], tmp_path, name="quad_controller")
    h = (tmp_path / "mpc_fallback.h").read_text()
    assert "int quad_mpc_solve(quad_mpc_state *m, const double *y, double *u_c);" in h
    so = build([tmp_path / "mpc_fallback.c", mpc["obj"]], tmp_path / "q.so", SHARED)
    c = CMPC(so, system.nx, system.nu, mpc["sizes"]["nw"], name="quad_controller")
    y = mpc["starts"][1]
    mpc["c"].reset()
    ok, u = c.solve(y)
    ok2, u2 = mpc["c"].solve(y)
    assert ok and ok2
    np.testing.assert_array_equal(u, u2)
    with pytest.raises(ValueError, match="identifier"):
        MPCCNames.of("not a name")


# ---- the filtered loop in C ----------------------------------------------------------------

_MAIN = r"""#include <stdio.h>

#include "controller.h"
#include "filter_check.h"
#include "mpc_fallback.h"

/* the filter's and the MPC's sizes agree (a negative array size otherwise) */
typedef char sizes_agree[PIMPCS_MPC_NX == PIMPCS_FILTER_NX && PIMPCS_MPC_NU == PIMPCS_NU ? 1 : -1];

static const double Y[%(n)d][PIMPCS_FILTER_NX] = {%(states)s};
static pimpcs_mpc_state m;

int main(void)
{
    double u_c[PIMPCS_FILTER_NU], u_net[PIMPCS_NU];
    int k, i;
    pimpcs_mpc_reset(&m);
    for (k = 0; k < %(n)d; ++k) {
        int passed = pimpcs_filtered(Y[k], u_c), solved = -1, planned = -1;
        if (!passed) {
            solved = pimpcs_mpc_solve(&m, Y[k], u_c);
            if (!solved) {
                planned = pimpcs_mpc_rule(&m, u_c); /* the rule (solve wrote it too) */
            }
        } else {
            pimpcs_mpc_reset(&m); /* the network acts: the MPC's next solve starts cold */
        }
        pimpcs_controller(Y[k], u_net);
        printf("%%d %%d %%d", passed, solved, planned);
        for (i = 0; i < PIMPCS_FILTER_NU; ++i) {
            printf(" %%.17g %%.17g", u_c[i], u_net[i]);
        }
        printf("\n");
    }
    return 0;
}
"""


def _mlp(n_in, n_out, push):
    import torch

    from pimpcs.learn.model import MLP, ModelSettings

    torch.manual_seed(0)
    m = MLP(ModelSettings(), n_in, n_out).double()
    with torch.no_grad():
        m.net[-1].weight.mul_(0.2)
        m.net[-1].bias.fill_(push)
    return m.eval()


def test_a_plain_c99_main_runs_the_filtered_loop_with_the_mpc(mpc, tmp_path):
    """controller.c + filter_check.c + mpc_fallback.c + mpc_expert.c from ``export_all``, the
    loop of docs/pipeline.md ("The filter in C") on the states of a filtered closed loop with
    two infeasible states inserted after an MPC step: the verdicts, the solves' flags and the
    applied corrections of the Python filter (``SafetyFilter``, its MPC interpreted)."""
    system, st = mpc["system"], mpc["st"]
    P = np.diag(np.linspace(1.0, 2.0, system.nx))
    safety = SafetySettings(kind="filter", horizon=8, state_margin=0.05)
    model = _mlp(system.nx, system.nu, push=0.3)
    d = tmp_path / "controller"
    paths = export_all(model, d, system, P=P, safety=safety, mpc=st)
    assert {paths[k].name for k in ("mpc_solver", "mpc_header", "mpc_source")} == set(FILES)
    sysd = json.loads((d / "system.json").read_text())
    assert sysd["mpc_fallback"] == json.loads(json.dumps(mpc_manifest(system, st)))
    assert all((d / f).is_file() for f in sysd["mpc_fallback"]["files"])
    assert (d / "mpc_expert.c").read_text() == (mpc["dir"] / "mpc_expert.c").read_text()

    policy = SurrogatePolicy(model)
    interp = replace(st, backend="interpreted")

    def filt():
        f = SafetyFilter(policy, system, interp, P, safety)
        f.reset()
        return f

    # the states of a filtered closed loop, then two infeasible ones after an MPC step
    f, x, ys = filt(), mpc["loop"], []
    for _ in range(30):
        ys.append(x)
        x = plant_step_numpy(x[None], f(x[None]), system, 10)[0][0]
    fb = np.array([a[0] for a in f.fallbacks])
    j = int(np.flatnonzero(fb[:-1] & fb[1:])[-1]) + 1  # an MPC step after an MPC step
    ys = np.array([*ys[: j + 1], *mpc["bad"], *ys[j + 1 :]])
    # the reference: the Python filter on this sequence, one state per step
    f = filt()
    u_ref = np.array([f(y[None])[0] for y in ys])
    passed_ref = np.array([a[0] for a in f.checks]).astype(int)
    solved_ref = np.full(len(ys), -1)
    for step, _, ok, _, _ in f.solves:
        solved_ref[step] = int(ok)

    rows = ",\n".join("{" + ", ".join("%.17g" % v for v in y) + "}" for y in ys)
    main = tmp_path / "main.c"
    main.write_text(_MAIN % {"n": len(ys), "states": rows})
    flags = (*PLAIN_C99, "-ffp-contract=off", "-I", str(d))
    sources = [main, d / "controller.c", d / "filter_check.c", d / "mpc_fallback.c"]
    exe = build([*sources, mpc["obj"]], tmp_path / "loop", flags)  # mpc_expert.c built once
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    got = np.array([[float(v) for v in line.split()] for line in out.splitlines()])
    assert got.shape == (len(ys), 3 + 2 * system.nu)
    passed, solved, planned = got[:, :3].astype(int).T
    u, u_net = got[:, 3::2], got[:, 4::2]

    assert 0 < passed.sum() < len(ys)  # the network acts at some steps, the MPC at others
    np.testing.assert_array_equal(passed, passed_ref)
    np.testing.assert_array_equal(solved, solved_ref)
    assert (solved == 1).sum() >= 2 and list(solved[j + 1 : j + 3]) == [0, 0]
    assert list(planned[j + 1 : j + 3]) == [1, 0]  # the previous plan, then the safe default
    np.testing.assert_allclose(u, u_ref, rtol=0, atol=ATOL)
    np.testing.assert_allclose(u_net, policy(ys), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(u[j + 2], 0.0)


def test_no_filter_or_no_expert_settings_no_mpc_files(params, tmp_path):
    m = _mlp(6, 2, push=0.0)
    export_all(m, tmp_path / "a", params, P=np.eye(6), safety=SafetySettings(), mpc=MPCSettings())
    f = SafetySettings(kind="filter", horizon=3)
    export_all(m, tmp_path / "b", params, P=np.eye(6), safety=f)
    for sub in ("a", "b"):
        assert not any((tmp_path / sub / name).exists() for name in FILES)
        assert "mpc_fallback" not in json.loads((tmp_path / sub / "system.json").read_text())
