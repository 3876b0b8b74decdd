"""Fault injection, bad inputs: each is refused at start by the real ``python -m pimpcs``.

Every case exits 2, names the key (and the value where it has one), and leaves nothing behind:
no MLflow run and no cache entry. The command's Hydra entry point runs in this process (the
same code path as the CLI, with ``sys.argv`` set), because 55 fresh interpreters importing
torch, CasADi and cvxpy would cost minutes; a sample also goes through a real subprocess.
"""

import sys

import pytest

from tests.cli import TINY, mlflow_runs, run_cli

NAN6 = "[nan,0.5,0.1,0.2,0.2,0.2]"
CASES = [
    # fractional counts
    ("model.hidden=2.5", ["model.hidden", "2.5", "integer"]),
    ("start_states.n=2.5", ["start_states.n", "2.5", "integer"]),
    ("eval.test.n=2.5", ["eval.test.n", "2.5", "integer"]),
    ("sim.steps=2.5", ["sim.steps", "2.5", "integer"]),
    ("train.threads=1.5", ["train.threads", "1.5", "integer"]),
    ("eval.timing_runs=0.5", ["eval.timing_runs", "0.5", "integer"]),
    ("seed=1.5", ["seed", "1.5", "integer"]),
    ("n_jobs=1.5", ["n_jobs", "1.5", "integer"]),
    ("scenario.delay.delay=1.5", ["scenario.delay.delay", "1.5", "integer"]),
    # NaN and infinity
    ("lyapunov.trace=nan", ["lyapunov.trace", "nan", "finite"]),
    ("lyapunov.eps=nan", ["lyapunov.eps", "nan", "finite"]),
    ("expert.q=[nan,1,10,5,5,0.5]", ["expert.q", "nan", "finite"]),
    ("dynamics.u_min=nan", ["dynamics.u_min", "nan", "finite"]),
    (f"aux.origin_halfwidth={NAN6}", ["aux.origin_halfwidth", "nan", "finite"]),
    ("+start_states.spacing=nan", ["start_states.spacing", "nan", "finite"]),
    ("weights.w1=nan", ["weights.w1", "nan", "finite"]),
    ("weights.w3=inf", ["weights.w3", "inf", "finite"]),
    ("train.lr=nan", ["train.lr", "nan", "finite"]),
    ("scenario.wind.wind=[nan,0]", ["scenario.wind.wind", "nan", "finite"]),
    # ranges
    ("dynamics.u_min=100", ["dynamics.u_min", "100", "u_max"]),
    ("expert.max_iter=0", ["expert.max_iter", "0", ">= 1"]),
    ("seed=-1", ["seed", "-1", ">= 0"]),
    ("n_jobs=0", ["n_jobs", "0", ">= 1"]),
    ("weights.w4=-1", ["weights.w4", "-1", ">= 0"]),
    ("train.lr=0", ["train.lr", "0", "> 0"]),
    ("train.batch_size=0", ["train.batch_size", "0", ">= 1"]),
    ("model.depth=0", ["model.depth", "0", ">= 1"]),
    ("expert.horizon=0", ["expert.horizon", "0", ">= 1"]),
    ("expert.constraint_margin=0.6", ["expert.constraint_margin", "0.6", "< 0.5"]),
    ("dynamics.m=0", ["dynamics.m", "0", "> 0"]),
    ("dynamics.J=-1", ["dynamics.J", "-1", "> 0"]),
    ("aux.n_in=-5", ["aux.n_in", "-5", ">= 0"]),
    ("aux=hull aux.hull_k=1", ["aux.hull_k", "1", ">= 2"]),
    ("sim.substeps=0", ["sim.substeps", "0", ">= 1"]),
    ("lyapunov.decrease=1.0", ["lyapunov.decrease", "1.0", "< 1"]),
    ("lyapunov.eps=2", ["lyapunov.eps", "2", "trace"]),
    ("eval.val.n=0", ["eval.val.n", "0", ">= 1"]),
    ("scenario.lag.lag_tau=-0.1", ["scenario.lag.lag_tau", "-0.1", ">= 0"]),
    ("scenario.rotor_fault.input_loss=1.0", ["scenario.rotor_fault.input_loss", "< 1"]),
    ("scenario.mismatch.param_scale.m=[1.2,0.8]", ["scenario.mismatch.param_scale.m", "lo <= hi"]),
    ("eval.val.seed=2", ["eval.val.seed", "eval.test.seed"]),
    # lengths, types, choices
    ("expert.r=[1.0]", ["expert.r", "2 entries"]),
    ("dynamics.stab_q=[1,2,3]", ["dynamics.stab_q", "list of 4"]),
    ("start_states.low=[0,0,0]", ["start_states.low", "6 entries"]),
    ("scenario.noise.noise_std=[0.1]", ["scenario.noise.noise_std", "6 entries"]),
    ("eval.plots=nope", ["eval.plots", "nope", "true or false"]),
    ("model.normalize=maybe", ["model.normalize", "maybe", "true or false"]),
    ("train.dtype=float16", ["train.dtype", "float16", "float32"]),
    ("train.l2_scaling=meters", ["train.l2_scaling", "meters", "increments"]),
    ("expert.fallback=snopt", ["expert.fallback", "snopt", "ipopt"]),
    ("expert.backend=jit", ["expert.backend", "jit", "generated", "interpreted"]),
    ("scenario=[]", ["scenario", "nominal"]),
    ("+model.width=3", ["model.width", "not a setting", "hidden"]),
    # tracking URIs and paths
    ("tracking.uri=bogus://x", ["tracking.uri", "bogus://x", "sqlite"]),
    ("tracking.uri=sqlite:////proc/x.db", ["tracking.uri", "/proc", "cannot create files"]),
    ("tracking.uri=sqlite:////no/such/dir/x.db", ["tracking.uri", "/no/such/dir"]),
    ("cache_dir=afile", ["cache_dir", "afile", "not a directory"]),
]


def _main_in_process(args: list[str], cwd, monkeypatch, capsys) -> tuple[int, str]:
    from hydra.core.global_hydra import GlobalHydra

    from pimpcs.cli.main import main

    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", ["pimpcs", *args])
    GlobalHydra.instance().clear()
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main()
    return e.value.code, capsys.readouterr().err


def _leftovers(d) -> tuple[list, bool]:
    runs = mlflow_runs(d / "mlflow.db")[1] if (d / "mlflow.db").exists() else []
    return runs, (d / ".cache").exists()


def test_at_least_40_cases():
    assert len(CASES) >= 40


@pytest.mark.parametrize("override,expect", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_refused_at_start(tmp_path, monkeypatch, capsys, override, expect):
    (tmp_path / "afile").write_text("not a directory")
    code, err = _main_in_process([*TINY, *override.split()], tmp_path, monkeypatch, capsys)
    assert code == 2, (override, code, err[-1500:])
    for e in expect:
        assert e in err, (override, e, err[-1500:])
    assert "Traceback" not in err
    assert _leftovers(tmp_path) == ([], False)


@pytest.mark.slow
@pytest.mark.parametrize(
    "override", ["model.hidden=2.5", "tracking.uri=bogus://x", "scenario.wind.wind=[nan,0]"]
)
def test_bad_input_through_a_real_subprocess(tmp_path, override):
    p = run_cli([*TINY, override], tmp_path, timeout=180)
    assert p.returncode == 2, p.stderr[-1500:]
    assert override.split("=")[0] in p.stderr and "Traceback" not in p.stderr
    assert _leftovers(tmp_path) == ([], False)
