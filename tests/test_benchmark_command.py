"""``python -m pimpcs.benchmark`` on controllers made in the test, and the baselines."""

import json

import pytest
import torch

from pimpcs.evaluation.baselines import LQRPolicy
from pimpcs.expert import MPCSettings
from pimpcs.systems.planar_quadrotor import QuadrotorParams
from tests.cli import linear_controller, run_cli

pytestmark = pytest.mark.slow

# tiny suite: three scenarios, a few short episodes
SUITE = [
    "start_states=random",
    "start_states.n=3",
    "sim.steps=60",
    "eval.test.n=4",
    "eval.val.n=2",
    "n_jobs=1",
    "scenario=[planar_quadrotor/nominal,planar_quadrotor/ood,planar_quadrotor/wind]",
    "expert.backend=interpreted",  # as tests/cli.py's TINY: no solver compiled per fresh cache
]


class Zero(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.zeros(s.shape[0], 2, dtype=s.dtype)


def _export(module: torch.nn.Module, d):
    d.mkdir()
    torch.jit.save(torch.jit.script(module), str(d / "controller.pt"))
    QuadrotorParams().write_system_json(d / "system.json")
    return d


@pytest.fixture(scope="module")
def zero_bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    d = _export(Zero(), root / "zero")
    p = run_cli([*SUITE, f"controller_dir={d}"], root, module="pimpcs.benchmark")
    assert p.returncode == 0, p.stderr[-3000:]
    return root, d, p


def test_json_has_every_scenario_and_baseline(zero_bench):
    _, d, p = zero_bench
    res = json.loads((d / "benchmark.json").read_text())
    assert set(res["scenarios"]) == {"nominal", "ood", "wind"}
    assert set(res["baselines"]) == {"mpc", "lqr", "zero"}
    for name, m in res["scenarios"].items():
        assert 0 <= m["success_rate"] <= 1 and 0 <= m["safe_rate"] <= 1
        for b in ("mpc", "lqr", "zero"):
            assert set(res["baselines"][b][name]) >= {"success_rate", "safe_rate", "cost_ratio"}
    assert "| nominal | controller |" in p.stdout and "| wind | mpc |" in p.stdout


def test_zero_controller_is_the_zero_baseline(zero_bench):
    # an independent check of the plumbing: the same closed loop gives the same numbers
    _, d, _ = zero_bench
    res = json.loads((d / "benchmark.json").read_text())
    for name, m in res["scenarios"].items():
        assert m.pop("nonfinite_rate") == 0.0  # the controller's own: a finite zero output
        for k, v in m.items():
            assert v == pytest.approx(res["baselines"]["zero"][name][k], abs=1e-9), (name, k)
    # and the MPC against itself costs exactly 1
    assert all(m["cost_ratio"] == 1.0 for m in res["baselines"]["mpc"].values())


def test_linear_controller_is_the_lqr_baseline_and_cache_is_reused(zero_bench):
    root, _, _ = zero_bench
    p = QuadrotorParams()
    mpc = MPCSettings().for_system(p)  # q, r: the system's defaults, as the CLI resolves them
    lqr = LQRPolicy(p, mpc.q, mpc.r)
    d = _export(linear_controller(lqr.K, lqr.s_ref), root / "linear")
    out = root / "lin.json"
    r = run_cli([*SUITE, f"controller_dir={d}", f"out={out}"], root, module="pimpcs.benchmark")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "cache miss" not in r.stderr  # D, P, MPC episodes and baselines all reused
    res = json.loads(out.read_text())
    for name, m in res["scenarios"].items():
        b = res["baselines"]["lqr"][name]
        assert m["success_rate"] == b["success_rate"] and m["safe_rate"] == b["safe_rate"]
        assert m["cost_ratio"] == pytest.approx(b["cost_ratio"], rel=1e-3)


class Wild(torch.nn.Module):
    """Commands far past the thrust limits: the safety filter rejects every step."""

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.full((s.shape[0], 2), 50.0, dtype=s.dtype)


def test_filtered_always_failing_controller_is_the_mpc_with_bounds(zero_bench):
    root, _, _ = zero_bench
    d = _export(Wild(), root / "wild")
    out = root / "wild.json"
    args = [*SUITE, f"controller_dir={d}", f"out={out}", "safety=filter", "cert.delta=0.1"]
    r = run_cli(args, root, module="pimpcs.benchmark")
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    from scipy.stats import binomtest

    for name, m in res["scenarios"].items():
        assert m["fallback_rate"] == 1.0
        mpc = res["baselines"]["mpc"][name]
        assert (m["success_rate"], m["safe_rate"]) == (mpc["success_rate"], mpc["safe_rate"])
        assert m["n_episodes"] == 4 and m["filter_step_ms_p99"] >= m["filter_step_ms_mean"] > 0
        k = round(m["success_rate"] * 4)
        ci = binomtest(k, 4, alternative="greater").proportion_ci(0.9, method="exact")
        assert m["success_lcb"] == pytest.approx(ci.low)
        # without the filter the controller crashes or flies off: reported beside it
        raw = res["unfiltered"][name]
        assert raw["success_rate"] == 0 and "success_lcb" in raw and "fallback_rate" not in raw
    assert "Certificate (exact Clopper-Pearson, confidence 0.90)" in r.stdout
    assert "| nominal | controller, unfiltered |" in r.stdout


@pytest.mark.parametrize(
    "args,expect",
    [
        (["controller_dir=/nonexistent"], ["controller_dir", "does not exist"]),
        (["cert.delta=1.5"], ["cert.delta", "1.5"]),
        (["safety=filter", "safety.horizon=0"], ["safety.horizon", "0"]),
        (["split=train"], ["split", "train", "val"]),
        (["scenario=[]"], ["scenario", "nominal"]),
        (["eval.test.n=0"], ["eval.test.n", "0"]),
    ],
)
def test_bad_benchmark_input(zero_bench, tmp_path, args, expect, monkeypatch, capsys):
    """Refused at start with exit 2, the key named, no cache made: the command's entry point
    in this process (``sys.argv`` set, tests/refusals.py)."""
    from pimpcs.cli.commands import benchmark_main
    from tests.refusals import run_hydra

    _, d, _ = zero_bench
    argv = [*SUITE, f"controller_dir={d}", *args]
    code, err = run_hydra(benchmark_main, "pimpcs.benchmark", argv, tmp_path, monkeypatch, capsys)
    assert code == 2, err[-2000:]
    for e in expect:
        assert e in err, (e, err[-2000:])
    assert "Traceback" not in err
    assert not (tmp_path / ".cache").exists()


def test_mismatched_system_is_refused(zero_bench, tmp_path):
    _, d, _ = zero_bench
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "controller.pt").write_bytes((d / "controller.pt").read_bytes())
    sysd = json.loads((d / "system.json").read_text())
    sysd["params"]["m"] = 0.6  # system.json keeps the parameters under "params"
    (bad / "system.json").write_text(json.dumps(sysd))
    p = run_cli([*SUITE, f"controller_dir={bad}"], tmp_path, module="pimpcs.benchmark")
    assert p.returncode == 2 and "m=0.6" in p.stderr, p.stderr[-2000:]
