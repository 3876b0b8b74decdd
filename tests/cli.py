"""Helpers to run the real command line on tiny settings."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

TINY = [
    "start_states=random",
    "start_states.n=3",
    "sim.steps=100",
    "train.epochs=3",
    "train.threads=1",
    "eval.test.n=3",
    "eval.val.n=2",
    "eval.timing_runs=1",
    # what no test of a TINY run reads unless it asks (+PLOTS): the runtimes' latencies (exports,
    # gcc, 2,000 calls each: ~1.5 s a run) and the plots (~1.5 s)
    "eval.runtime_latency=false",
    "eval.plots=false",
    "aux.n_in=200",
    "aux.n_origin=100",
    "n_jobs=1",
    # CasADi's interpreter: on tiny data its slower solves cost less than building the generated
    # solver (~8 s) in every fresh cache (tests/test_expert_codegen.py tests the generated one)
    "expert.backend=interpreted",
]

# a TINY run that draws its plots (the case plots and diagnostics.png)
PLOTS = ["eval.plots=true"]

# TINY for a tuning study: without the keys its search space sets (overriding those is an error)
TINY_TUNE = [a for a in TINY if a.split("=")[0] not in ("train.epochs", "aux.n_in")]

# a tuning study on TINY data: few epochs and auxiliary states in the search space
TINY_SPACE = [
    "hydra.sweeper.search_space.epochs.low=2",
    "hydra.sweeper.search_space.epochs.high=4",
    "hydra.sweeper.search_space.epochs.step=1",
    "hydra.sweeper.search_space.n_aux.low=100",
    "hydra.sweeper.search_space.n_aux.high=300",
    "hydra.sweeper.search_space.n_aux.step=100",
]


def run_cli(
    args: list[str],
    cwd: Path,
    module: str = "pimpcs",
    check: bool = False,
    timeout: int = 600,
    extra_env: dict[str, str] | None = None,
    unset: tuple[str, ...] = (),
) -> subprocess.CompletedProcess:
    env = dict(os.environ, PIMPCS_PROGRESS="0", PYTHONWARNINGS="ignore", **(extra_env or {}))
    for k in unset:
        env.pop(k, None)
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        check=check,
        timeout=timeout,
    )


def mlflow_runs(db: Path, experiment: str = "pimpcs"):
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{db}")
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return client, []
    return client, client.search_runs([exp.experiment_id], max_results=1000)


def linear_controller(K, s_ref):
    """``u_c = -K (s - s_ref)``: the LQR baseline written as a TorchScript-able module."""
    import torch

    class Linear(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("K", torch.tensor(K, dtype=torch.float32))
            self.register_buffer("s_ref", torch.tensor(s_ref, dtype=torch.float32))

        def forward(self, s: torch.Tensor) -> torch.Tensor:
            return -(s - self.s_ref) @ self.K.T

    return Linear()
