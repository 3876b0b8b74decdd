"""Bring your own system: a plant defined in this test module (one class) and one YAML file,
run through the whole pipeline (expert data, P, training, scenario benchmark, export) by the
real command line, exactly as the docs' walkthrough (docs/systems.md) does it."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

from pimpcs.systems.base import System, backend
from pimpcs.util.schema import setting, validate
from tests.cli import mlflow_runs, run_cli

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class SlidingMass(System):
    """A mass on a rail pushed by a force: ``s = [p, v]``, ``pdd = F / mass``; a wall at
    ``p >= -wall``; goal: at rest within 5 cm of the origin."""

    name: ClassVar[str] = "sliding_mass"
    state_names: ClassVar[tuple[str, ...]] = ("p", "v")
    input_names: ClassVar[tuple[str, ...]] = ("F",)
    mismatch_params: ClassVar[tuple[str, ...]] = ("mass",)
    ode: ClassVar[str] = "pd = v; vd = F / mass"
    default_q: ClassVar[tuple[float, ...]] = (1.0, 0.5)
    default_r: ClassVar[tuple[float, ...]] = (0.1,)
    plot_series: ClassVar[tuple[int, ...]] = (0, 1)

    mass: float = setting(1.0, gt=0)
    dt_c: float = setting(0.1, gt=0)
    f_max: float = setting(2.0, gt=0)
    wall: float = setting(1.0, gt=0)

    def __post_init__(self) -> None:
        validate(self, "dynamics")

    def f(self, s: Any, u: Any, w: Any = None, q: Any = None) -> Any:
        p = self if q is None else q
        _, _, c, stack = backend(s)
        return stack([c(s, 1), c(u, 0) / p.mass])

    @property
    def u_e(self) -> np.ndarray:
        return np.zeros(1)

    @property
    def u_lower(self) -> np.ndarray:
        return np.array([-self.f_max])

    @property
    def u_upper(self) -> np.ndarray:
        return np.array([self.f_max])

    @property
    def state_lower(self) -> np.ndarray:
        return np.array([-self.wall, -np.inf])

    @property
    def goal_lower(self) -> np.ndarray:
        return np.array([-0.05, -0.05])

    @property
    def goal_upper(self) -> np.ndarray:
        return np.array([0.05, 0.05])

    @property
    def start_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return (0.5, 0.0), (2.0, 0.0)

    @property
    def ood_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return (0.2, -0.5), (2.5, 0.5)


# The one YAML a user writes (conf/dynamics/sliding_mass.yaml in their search path).
YAML = """\
# @package _global_
defaults:
  - /scenario: [generic/nominal, generic/ood]
  - /start_states: grid
dynamics:
  _target_: tests.test_byo_system.SlidingMass
  mass: 1.0
  f_max: 2.0
"""


@pytest.mark.slow
def test_a_system_of_ones_own_runs_the_whole_pipeline(tmp_path: Path) -> None:
    conf = tmp_path / "myconf"
    (conf / "dynamics").mkdir(parents=True)
    (conf / "dynamics" / "sliding_mass.yaml").write_text(YAML)
    args = [
        f"hydra.searchpath=[file://{conf}]",
        "dynamics=sliding_mass",
        "start_states.spacing=0.5",  # grid p in {0.5, 1, 1.5, 2}: 4 expert rollouts
        "sim.steps=60",
        "train.epochs=5",
        "train.threads=1",
        "eval.test.n=6",
        "eval.val.n=3",
        "eval.timing_runs=1",
        "aux.n_in=200",
        "aux.n_origin=100",
        "n_jobs=1",
    ]
    p = run_cli(args, tmp_path, extra_env={"PYTHONPATH": str(ROOT)})
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    client, runs = mlflow_runs(tmp_path / "mlflow.db")
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    r = runs[0]
    for k in ("nominal/success_rate", "ood/safe_rate", "suite_success_rate", "val/success_rate"):
        assert 0.0 <= r.data.metrics[k] <= 1.0, k
    art = Path(client.download_artifacts(r.info.run_id, "", str(tmp_path / "art")))
    sysj = json.loads((art / "controller" / "system.json").read_text())
    assert sysj["model"] == "sliding_mass" and sysj["nx"] == 2 and sysj["nu"] == 1
    assert sysj["state_lower"] == [-1.0, None] and sysj["u_upper"] == [2.0]
    bench = json.loads((art / "benchmark.json").read_text())
    base = bench["baselines"]
    # Independent expectations from the physics: an MPC on a double integrator brings every
    # start at rest to the origin within 6 s; with no correction and no stabilizer the mass
    # stays where it starts at rest, 0.5 m or more from the goal, and never meets the wall.
    assert base["mpc"]["nominal"]["success_rate"] == 1.0
    assert base["zero"]["nominal"]["success_rate"] == 0.0
    assert base["zero"]["nominal"]["safe_rate"] == 1.0
    assert base["zero"]["nominal"]["final_error"] >= 0.5
    assert (art / "plots" / "case1.png").is_file()
