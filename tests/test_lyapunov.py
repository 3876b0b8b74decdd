import numpy as np
import pytest

from pimpcs.learn.lyapunov import LyapunovSettings, V, decrease_rate, features, fit_P


def _stable_linear(n_traj=40, T=60, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    A = np.eye(6) + 0.05 * np.array(
        [
            [-1, 1, 0, 0, 0, 0],
            [-1, -1, 0, 0, 0, 0],
            [0, 0, -2, 0.5, 0, 0],
            [0, 0, -0.5, -2, 0, 0],
            [0, 0, 0, 0, -0.5, 0],
            [0, 0, 0, 0, 0.3, -1.5],
        ]
    )
    assert np.max(np.abs(np.linalg.eigvals(A))) < 1
    x = rng.normal(size=(n_traj, 6))
    S, SP = [], []
    for _ in range(T):
        xn = x @ A.T + noise * rng.normal(size=x.shape)
        S.append(x)
        SP.append(xn)
        x = xn
    return np.concatenate(S), np.concatenate(SP)


def test_features_reproduce_quadratic_form(rng):
    s = rng.normal(size=(10, 6))
    M = rng.normal(size=(6, 6))
    P = M + M.T
    iu = np.triu_indices(6)
    np.testing.assert_allclose(features(s) @ P[iu], V(s, P))


def test_fit_certifies_stable_linear_system():
    s, sp = _stable_linear()
    fit = fit_P(s, sp, LyapunovSettings())
    eig = np.linalg.eigvalsh(fit.P)
    assert eig.min() >= 1e-3 - 1e-6  # positive definite, P >= eps I
    assert np.trace(fit.P) == pytest.approx(6.0, rel=1e-6)  # normalised
    assert np.allclose(fit.P, fit.P.T)
    assert fit.decrease_rate >= 0.99
    assert decrease_rate(s, sp, fit.P) == fit.decrease_rate


def test_normalisation_prevents_degenerate_solution():
    # noisy data: no quadratic V decreases everywhere; without normalisation P -> 0 would win
    s, sp = _stable_linear(noise=0.3)
    fit = fit_P(s, sp, LyapunovSettings())
    assert np.trace(fit.P) == pytest.approx(6.0, rel=1e-6)
    assert fit.objective > 0


def test_bad_settings():
    with pytest.raises(ValueError, match="eps"):
        LyapunovSettings(eps=2.0).for_states(6)  # eps vs trace (= n by default) needs n
    with pytest.raises(ValueError, match="solver"):
        LyapunovSettings(solver="NOPE")


def test_a_reduced_accuracy_fit_is_logged_not_warned(monkeypatch, caplog):
    """cvxpy's "Solution may be inaccurate" UserWarning (status optimal_inaccurate, what
    Clarabel returns on the expert's D) becomes one explained log line; the fit is kept."""
    import logging
    import warnings

    import cvxpy as cp

    real = cp.Problem.solve

    def inaccurate(self, *a, **k):
        out = real(self, *a, **k)
        warnings.warn("Solution may be inaccurate. Try another solver", UserWarning, stacklevel=1)
        self._status = "optimal_inaccurate"
        return out

    monkeypatch.setattr(cp.Problem, "solve", inaccurate)
    s, sp = _stable_linear()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning escaping the fit fails the test
        with caplog.at_level(logging.INFO, logger="pimpcs.learn.lyapunov"):
            fit = fit_P(s, sp, LyapunovSettings())
    assert fit.status == "optimal_inaccurate"
    assert "reduced accuracy" in caplog.text and "optimal_inaccurate" in caplog.text
    assert fit.decrease_rate >= 0.99
