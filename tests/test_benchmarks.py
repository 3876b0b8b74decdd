"""The benchmark scripts run (tiny arguments): a refactor must not leave one broken."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_controller_prints_its_json() -> None:
    r = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_controller.py"), "--calls", "200",
         "--c-calls", "2000", "--c-runs", "1", "--mpc-steps", "5"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout[r.stdout.index("{") :])
    assert set(out["mpc_over"]) == {"torchscript", "onnxruntime", "numpy", "c_ctypes", "c_loop"}
    # every runtime computes the same network as the numpy forward
    assert all(v <= 1e-5 for v in out["max_abs_diff_vs_numpy"].values())
