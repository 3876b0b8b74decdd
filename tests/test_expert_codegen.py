"""The expert's generated solver against CasADi's interpreted one.

The reference is CasADi's own interpreted ``sqpmethod`` + ``qrqp`` (its virtual machine and its
solver statistics), run on the same stored closed-loop states from the same warm starts; ipopt
gives a second, independent solution of the same NLP.
"""

import logging

import numpy as np
import pytest

from pimpcs.expert import NMPC, MPCSettings, codegen
from pimpcs.expert.data import expert_rollouts, generate_rollouts
from pimpcs.expert.mpc import for_workers, solver_library
from pimpcs.simulation.simulate import SimSettings
from pimpcs.systems.cartpole import CartPole
from pimpcs.util.cache import ArtifactCache, cache_key

SIM = SimSettings(steps=60)
PAPER = MPCSettings(q=(1.0, 20.0, 10.0, 1.0, 0.5, 0.5), r=(0.5, 0.5), state_constraints=False)


def _pair(system, st, steps_of):
    """Both backends solving the interpreted closed loop's states, each warm-started along its
    own solves: (u interpreted, u generated, stats interpreted, stats generated)."""
    interp = NMPC(system, MPCSettings(**{**st.__dict__, "backend": "interpreted"}))
    gen = NMPC(system, MPCSettings(**{**st.__dict__, "backend": "generated"}))
    assert (interp.backend, gen.backend) == ("interpreted", "generated")
    ua, ub, sa, sb = [], [], [], []
    for states in steps_of:
        interp.reset()
        gen.reset()
        for s in states:
            a, x = interp.solve(s)
            b, y = gen.solve(s)
            ua.append(a)
            ub.append(b)
            sa.append(x)
            sb.append(y)
    return np.array(ua), np.array(ub), sa, sb


@pytest.mark.parametrize("which", ["nmpc", "paper", "cartpole"])
def test_generated_solver_gives_the_interpreted_solutions(params, which):
    system = CartPole() if which == "cartpole" else params
    st = PAPER if which == "paper" else MPCSettings()
    st = MPCSettings(**{**st.__dict__, "fallback": None})
    if which == "cartpole":
        s0 = np.array([[0.5, 0.0, 0.4, 0.0], [-0.6, 0.3, -0.3, 0.0]])
    else:
        s0 = np.array([[-2.5, 6.5, 0, 0, 0, 0], [2.0, 3.5, 0.3, 0.5, -0.5, 0.0]])
    ref = generate_rollouts(
        system, MPCSettings(**{**st.__dict__, "backend": "interpreted"}), SIM, s0, n_jobs=1
    )
    ua, ub, sa, sb = _pair(system, st, [r[:-1] for r in ref.states])
    ok = np.array([x.success for x in sa])
    assert ok.mean() > 0.9
    # same algorithm, same NLP: the same iterates up to rounding
    np.testing.assert_allclose(ub[ok], ua[ok], atol=1e-7)
    # the success criterion (KKT residuals below CasADi's tolerances) says what CasADi says
    assert [y.success for y in sb] == ok.tolist()
    # the iteration count read back from the generated loop is CasADi's own count
    assert [y.iterations for y in sb] == [x.iterations for x in sa]
    assert all(y.wall_s > 0 for y in sb)


def test_generated_solution_is_the_nlps_optimum(params):
    """ipopt (an interior-point method, another code) solves the same NLP to the same input."""
    s0 = np.array([1.5, 4.0, 0.2, -0.3, 0.4, 0.0])
    gen = NMPC(params, MPCSettings(backend="generated", fallback=None))
    ipopt = NMPC(params, MPCSettings(solver="ipopt", fallback=None))
    (ug, sg), (ui, si) = gen.solve(s0), ipopt.solve(s0)
    assert sg.success and si.success
    np.testing.assert_allclose(ug, ui, atol=1e-5)


def test_a_failed_generated_solve_is_reported_and_falls_back(params):
    far = np.array([2.5, 6.5, 0.5, 2.0, -2.0, 1.0])
    one = NMPC(params, MPCSettings(max_iter=1, fallback=None, backend="generated"))
    _, st = one.solve(far)
    assert not st.success and st.iterations == 1
    assert st.status == "Maximum_Iterations_Exceeded"
    retry = NMPC(params, MPCSettings(max_iter=1, fallback="ipopt", backend="generated"))
    _, st2 = retry.solve(far)
    assert st2.fallback_used and st2.success and st2.solver == "ipopt"


def test_without_a_compiler_the_interpreted_solver_runs(params, monkeypatch, caplog):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setattr("shutil.which", lambda name: None)
    monkeypatch.setattr(codegen, "_BUILD_FAILED", [])
    codegen._process_library.cache_clear()
    st = MPCSettings(horizon=7)  # settings no other test has built
    with caplog.at_level(logging.WARNING, logger="pimpcs.expert.codegen"):
        m = NMPC(params, st)
    assert m.backend == "interpreted"
    assert "interpreted CasADi solver" in caplog.text
    u, s = m.solve(np.array([1.0, 4.0, 0, 0, 0, 0]))
    assert s.success and np.all(np.isfinite(u))
    with pytest.raises(RuntimeError, match="expert.backend=generated"):
        NMPC(params, MPCSettings(horizon=7, backend="generated"))
    assert for_workers(params, st, None) == (MPCSettings(horizon=7, backend="interpreted"), None)
    codegen._process_library.cache_clear()


def test_the_library_is_cached_verified_and_shared_by_workers(params, tmp_path):
    st = MPCSettings(horizon=8)
    lib = solver_library(params, st, str(tmp_path))
    entries = list((tmp_path / "expert_solvers").glob("*/pimpcs_mpc.so"))
    assert [str(e) for e in entries] == [lib]
    mtime = entries[0].stat().st_mtime_ns
    assert solver_library(params, st, str(tmp_path)) == lib  # a hit: not rebuilt
    assert entries[0].stat().st_mtime_ns == mtime
    # the workers of a cached expert stage load that library (2 worker processes)
    s0 = np.array([[1.0, 4.0, 0, 0, 0, 0], [-1.0, 5.0, 0, 0, 0, 0]])
    r, _, _ = expert_rollouts(ArtifactCache(tmp_path), params, st, SIM, s0, n_jobs=2)
    assert r.solve_ok.all() and (r.iterations >= 0).all()
    assert len(list((tmp_path / "expert_solvers").glob("*/pimpcs_mpc.so"))) == 1
    # a damaged library fails the cache's check and is rebuilt, not loaded
    entries[0].write_bytes(b"not a library")
    lib2 = solver_library(params, st, str(tmp_path))
    assert NMPC(params, st, library=lib2).solve(s0[0])[1].success


def test_the_backend_is_not_part_of_a_cache_key():
    a, b = MPCSettings(backend="interpreted"), MPCSettings(backend="generated")
    assert cache_key({"expert": a}) == cache_key({"expert": b})
    assert cache_key({"expert": a}) != cache_key({"expert": MPCSettings(horizon=19)})


def test_filter_fallback_uses_the_generated_solver(params, tmp_path):
    from pimpcs.evaluation.safety import SafetyFilter, SafetySettings

    P = np.eye(params.nx)
    filt = SafetyFilter(
        lambda s: np.zeros((len(s), params.nu)), params, MPCSettings(), P,
        SafetySettings(kind="filter", horizon=3), compiled=False, cache_root=str(tmp_path),
    )  # fmt: skip
    assert filt.expert.backend == "generated"
    assert list((tmp_path / "expert_solvers").glob("*/pimpcs_mpc.so"))


def _counting(src: str) -> str:
    """``src`` counting its QR factorizations and its QPs (qrqp's resets) in two globals."""
    for fn, counter in (("void casadi_qr(", "qrs"), ("int casadi_qrqp_reset(", "qps")):
        i = src.index(fn)
        body = src.index("{", i) + 1
        src = f"{src[:i]}long long test_{counter} = 0;\n{src[i:body]} test_{counter}++;{src[body:]}"
    return src


def test_the_reused_factorization_changes_no_iterate_and_saves_qrs(params, tmp_path):
    """Generated with and without the reuse (both counting their QRs and QPs), along stored
    closed-loop states: the same iterates and multipliers bit for bit; every QP factorizes at
    least once, and fewer QRs in all. Hovering 3 m above the goal, where the warm QP is one
    full step that changes no bound, CasADi's loop factorizes twice (the step, then the pass
    that confirms it) and the reuse once."""
    import ctypes

    from pimpcs.expert.mpc import _compiled, _nlp, generated_source
    from pimpcs.util.ccompile import build

    st = MPCSettings(horizon=10, fallback=None).for_system(params)
    nlp = _nlp(params, st)[0]
    assert codegen.reuses_factorization(_compiled(params, st)[-1])
    libs = {}
    for reuse in (True, False):
        src = generated_source(nlp, st.max_iter, reuse_factorization=reuse)
        assert codegen.reuses_factorization(src) == reuse
        c = tmp_path / f"reuse_{reuse}.c"
        c.write_text(_counting(src))
        flags = ["-std=c99", "-O1", "-shared", "-fPIC", codegen.FLAGS[-1]]
        libs[reuse] = str(build([c], tmp_path / f"reuse_{reuse}.so", flags))
    mpcs = {k: NMPC(params, st, library=v) for k, v in libs.items()}
    count = {
        k: {n: ctypes.c_longlong.in_dll(m._generated.lib, f"test_{n}") for n in ("qrs", "qps")}
        for k, m in mpcs.items()
    }
    ref = generate_rollouts(
        params, MPCSettings(horizon=10, fallback=None, backend="interpreted"), SIM,
        np.array([[-2.5, 6.5, 0, 0, 0, 0], [2.0, 3.5, 0.3, 0.5, -0.5, 0.0]]), n_jobs=1,
    )  # fmt: skip
    for states in ref.states:
        for m in mpcs.values():
            m.reset()
        for s in states[:-1]:
            before = {k: c["qrs"].value for k, c in count.items()}
            qps = count[True]["qps"].value
            (ua, sa), (ub, sb) = mpcs[True].solve(s), mpcs[False].solve(s)
            np.testing.assert_array_equal(ua, ub)
            for w in ("_w0", "_lam_g0", "_lam_x0"):
                np.testing.assert_array_equal(getattr(mpcs[True], w), getattr(mpcs[False], w))
            assert (sa.success, sa.iterations) == (sb.success, sb.iterations)
            assert count[True]["qrs"].value - before[True] >= count[True]["qps"].value - qps
    assert count[True]["qps"].value == count[False]["qps"].value > 0
    assert count[True]["qrs"].value < 0.75 * count[False]["qrs"].value
    hover = np.array([0.0, 3.0, 0.0, 0.0, 0.0, 0.0])
    for m in mpcs.values():
        m.reset()
        m.solve(hover)  # the warm start of the next solve
    before = {k: (c["qrs"].value, c["qps"].value) for k, c in count.items()}
    for m in mpcs.values():
        assert m.solve(hover)[1].success
    qrs = {k: c["qrs"].value - before[k][0] for k, c in count.items()}
    qps = {k: c["qps"].value - before[k][1] for k, c in count.items()}
    assert qps == {True: 1, False: 1} and qrs == {True: 1, False: 2}


def test_the_success_check_is_sqpmethods_criterion(params):
    """The generated check against numpy on CasADi's interpreted KKT function: the largest
    bound violation of x and g, the largest entry of the Lagrangian's gradient; a NaN anywhere
    fails the solve whatever the maxima say."""
    m = NMPC(params, MPCSettings(fallback=None, backend="generated"))
    gen = m._generated
    from pimpcs.expert.mpc import _compiled, _nlp

    st = m.settings
    kkt = codegen.kkt_function(_nlp(params, st)[0])
    rng = np.random.default_rng(3)
    for scale in (1e-9, 1e-3, 1.0):
        gen.x[:] = rng.normal(size=gen.nw) * 3
        gen.lam_g[:] = rng.normal(size=gen.ng) * scale
        gen.lam_x[:] = rng.normal(size=gen.nw) * scale
        gen.check()
        g, grad = (np.asarray(v).ravel() for v in kkt(gen.x, gen.lam_g, gen.lam_x))
        pr = max(np.max(gen.lbx - gen.x), np.max(gen.x - gen.ubx), np.max(gen.lbg - g),
                 np.max(g - gen.ubg), 0.0)  # fmt: skip
        np.testing.assert_allclose(gen.residuals[:2], [pr, np.max(np.abs(grad))], rtol=1e-12)
        assert np.isfinite(gen.residuals[2])
    gen.x[5] = np.nan
    gen.check()
    assert not np.isfinite(gen.residuals[2])
    assert _compiled(params, st)[-1] is not None
