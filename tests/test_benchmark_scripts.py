"""The benchmark scripts run (tiny arguments): a refactor must not leave one broken."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_json(script: str, *args: str, timeout: int = 300) -> dict:
    """``benchmarks/<script>`` with ``args``: it exits 0 and prints its JSON last."""
    r = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout[r.stdout.index("{") :])


@pytest.mark.slow
def test_bench_controller_prints_its_json() -> None:
    out = run_json(
        "bench_controller.py", "--calls", "200", "--c-calls", "2000", "--c-runs", "1",
        "--mpc-steps", "5",
    )  # fmt: skip
    assert set(out["mpc_over"]) == {"torchscript", "onnx", "numpy", "c_ctypes", "c_loop"}
    # every runtime computes the same network as the numpy forward
    assert all(v <= 1e-5 for v in out["max_abs_diff_vs_numpy"].values())


@pytest.mark.slow
def test_bench_filter_prints_its_json() -> None:
    out = run_json(
        "bench_filter.py", "--calls", "200", "--py-calls", "20", "--steps", "40",
        "--c-repeats", "1", timeout=600,
    )  # fmt: skip
    assert out["check_us"]["verdicts_agree"] and out["check_us"]["compiled_is_c"]
    assert set(out["mpc"]) == {"generated", "interpreted"}
    assert out["mpc"]["generated"]["backend"] == "generated"
    # the C program ran the check on every landing state and the MPC along the landing
    c = out["deployed_c"]
    assert c["check_calls"] == 41 and c["mpc_failed_solves"] == 0
    assert 0 < c["check_median_us"] < c["mpc_solve_median_us"]


def test_disturbance_range_reports_the_observers_estimates_on_the_val_split() -> None:
    # a 0.5 N steady wind on a 0.486 kg vehicle is ~1.03 m/s^2 on x' (plus a 0.1 N gust)
    out = run_json(
        "disturbance_range.py", "--episodes", "1", "sim.steps=80", "eval.val.n=1",
        "expert.backend=interpreted",
        "scenario=[planar_quadrotor/nominal,planar_quadrotor/strong_wind,planar_quadrotor/delay]",
    )  # fmt: skip
    assert out["split"] == "val" and out["components"] == ["xdot", "ydot", "thetadot"]
    assert set(out["scenarios"]) == {"nominal", "strong_wind"}  # the delay needs no bound
    assert out["scenarios"]["nominal"]["max"] == [0.0, 0.0, 0.0]
    assert 0.8 < out["scenarios"]["strong_wind"]["max"][0] < 1.4
    assert out["suggested_bound"][0] == round(1.25 * out["suite_max"][0], 2)


def test_bench_verify_prints_its_json() -> None:
    out = run_json(
        "bench_verify.py", "--tiny", "--growth", "1", "--shell-limit", "5", "--time-limit", "60"
    )  # fmt: skip
    p = out["proof"]
    assert p["level"] > 0 and p["boxes"] > 0 and p["boxes_per_s"] > 0
    assert len(out["growth"]) == 1 and out["growth"][0]["proved"]
