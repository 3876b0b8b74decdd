"""Fault injection for the other commands: ``.benchmark``, ``.data`` and the store/path checks
they share with ``python -m pimpcs`` (the commands that read a store, ``.report``, ``.ui`` and
``.tune``, and the store checks themselves: tests/test_bad_commands_stores.py).

Each case exits 2 (130/143 for a signal), names the option or file, prints no traceback and
leaves nothing behind: no ``mlflow.db``, no cache entry, no output file, and a foreign SQLite
file (an Optuna study, another program's database) byte-for-byte identical. The commands' entry
points run in this process with ``sys.argv`` set (tests/refusals.py), on tiny settings and
fail-fast paths.
"""

from __future__ import annotations

import os
import signal

import pytest

from tests.cli import TINY
from tests.refusals import (
    PROC,
    Flat,
    NaN,
    Raises,
    Three,
    Zero,
    assert_refused,
    assert_unchanged,
    controller_dir,
    eager_pt,
    make_files,
    run_hydra,
    sysjson_with,
)
from tests.test_bad_commands_stores import REPORT, TUNE


@pytest.fixture
def files(tmp_path):
    return make_files(tmp_path)


# ---- python -m pimpcs: foreign stores, uncreatable cache, unranged settings ----------------------

MAIN = [
    ("tracking.uri=sqlite:///optuna.db", ["tracking.uri", "optuna.db", "studies", "MLflow"]),
    ("tracking.uri=sqlite:///other.db", ["tracking.uri", "other.db", "notes", "MLflow store"]),
    ("tracking.uri=sqlite:///junk.db", ["tracking.uri", "junk.db", "not an SQLite database"]),
    ("tracking.uri=sqlite:///adir", ["tracking.uri", "adir", "not a file"]),
    (f"cache_dir={PROC}", ["cache_dir", PROC, "cannot create files"]),
    (f"cache_dir={PROC}/a/b", ["cache_dir", PROC, "cannot create files"]),
    ("cache_dir=afile/sub", ["cache_dir", "afile", "not a directory"]),
    ("safety=filter safety.state_margin=-10", ["safety.state_margin", "-10", ">= 0"]),
    ("safety=filter safety.state_margin=nan", ["safety.state_margin", "nan"]),
    (
        "scenario=[planar_quadrotor/nominal,planar_quadrotor/nominal]",
        ["scenario", "nominal", "more than once"],
    ),
    (
        "scenario=[planar_quadrotor/nominal,planar_quadrotor/wind,planar_quadrotor/wind]",
        ["scenario", "wind", "more than once"],
    ),
    ("data=dagger data.scenarios=[wind,wind]", ["data.scenarios", "wind", "more than once"]),
    # a closed port on 127.0.0.1: Ray 2.61 itself would call it an authentication failure
    ("backend=ray ray_address=127.0.0.1:1", ["ray_address", "127.0.0.1:1", "no Ray cluster"]),
    ("backend=ray ray_address=ray://127.0.0.1:1", ["ray_address", "no Ray cluster answers"]),
]


@pytest.mark.parametrize("override,expect", MAIN, ids=[c[0] for c in MAIN])
def test_main_run_refuses(tmp_path, files, monkeypatch, capsys, override, expect):
    from pimpcs.cli.main import main

    code, err = run_hydra(main, "pimpcs", [*TINY, *override.split()], tmp_path, monkeypatch, capsys)
    assert code == 2, (override, code, err[-1500:])
    for e in expect:
        assert e in err, (override, e, err[-1500:])
    assert "Traceback" not in err
    assert_unchanged(tmp_path, files)


def test_data_and_benchmark_refuse_an_unreachable_ray_cluster(tmp_path, files, monkeypatch, capsys):
    """``backend=ray`` with nothing listening at ``ray_address``: both other commands that run
    rollouts name the key before any work (no cache entry, no export)."""
    from pimpcs.cli.commands import benchmark_main, data_main

    ray = ["backend=ray", "ray_address=127.0.0.1:1"]
    for entry, name, extra in (
        (data_main, "pimpcs.data", [f"export_dir={tmp_path / 'out'}"]),
        (benchmark_main, "pimpcs.benchmark", [f"controller_dir={tmp_path / 'adir'}"]),
    ):
        code, err = run_hydra(entry, name, [*TINY, *ray, *extra], tmp_path, monkeypatch, capsys)
        assert_refused(code, err, ["ray_address", "127.0.0.1:1", "no Ray cluster"], name)
        assert_unchanged(tmp_path, files)
        assert not (tmp_path / "out").exists()


# ---- python -m pimpcs.benchmark ------------------------------------------------------------------

SYS_BAD = {
    "truncated": ('{"model": "planar_quad', ["system.json", "not valid JSON"]),
    "empty": ("", ["system.json", "not valid JSON"]),
    "list": ("[1, 2]", ["system.json", "JSON object"]),
    "other_system": (sysjson_with(model="cartpole"), ["system.json", "cartpole", "dynamics="]),
    "no_K": (sysjson_with(K=None), ["system.json", "missing key 'K'"]),
    "params_text": (
        sysjson_with(params={"m": "heavy"}),
        ["system.json", "params.m", "not numeric"],
    ),
}
PT_BAD = {
    "text": (None, b"not a torchscript file", ["controller.pt", "TorchScript"]),
    "empty": (None, b"", ["controller.pt", "TorchScript"]),
    "eager_state_dict": (None, "eager", ["controller.pt", "TorchScript"]),
    "raises": (Raises, None, ["controller.pt", "probe batch", "controller exploded"]),
    "three_outputs": (Three, None, ["controller.pt", "(3, 3)", "(batch, nu) = (3, 2)"]),
    "one_d_output": (Flat, None, ["controller.pt", "(3,)", "(batch, nu) = (3, 2)"]),
}


def _bench(tmp_path, args, monkeypatch, capsys):
    from pimpcs.cli.commands import benchmark_main

    return run_hydra(
        benchmark_main, "pimpcs.benchmark", [*TINY, *args], tmp_path, monkeypatch, capsys
    )


@pytest.mark.parametrize("case", sorted(SYS_BAD))
def test_benchmark_bad_system_json(tmp_path, files, monkeypatch, capsys, case):
    text, expect = SYS_BAD[case]
    d = controller_dir(tmp_path / "ctrl", sysjson=text)
    code, err = _bench(tmp_path, [f"controller_dir={d}"], monkeypatch, capsys)
    assert_refused(code, err, expect, case)
    assert_unchanged(tmp_path, files)
    assert sorted(p.name for p in d.iterdir()) == ["controller.pt", "system.json"]


@pytest.mark.parametrize("case", sorted(PT_BAD))
def test_benchmark_bad_controller(tmp_path, files, monkeypatch, capsys, case):
    module, pt, expect = PT_BAD[case]
    pt = eager_pt() if pt == "eager" else pt
    d = controller_dir(tmp_path / "ctrl", module=module or Zero, pt=pt)
    code, err = _bench(tmp_path, [f"controller_dir={d}"], monkeypatch, capsys)
    assert_refused(code, err, expect, case)
    assert_unchanged(tmp_path, files)
    assert sorted(p.name for p in d.iterdir()) == ["controller.pt", "system.json"]


BENCH_ARGS = [
    (f"out={PROC}/b.json", ["out", PROC, "cannot create files"]),
    ("out=adir", ["out", "adir", "is a directory"]),
    ("out=afile/b.json", ["out", "afile", "not a directory"]),
    (f"cache_dir={PROC}", ["cache_dir", PROC]),
    (
        "scenario=[planar_quadrotor/nominal,planar_quadrotor/nominal]",
        ["scenario", "more than once"],
    ),
    ("safety=filter safety.state_margin=-1", ["safety.state_margin", ">= 0"]),
    ("split=train", ["split", "train", "val"]),
    ("tracking.uri=sqlite:///optuna.db", ["tracking.uri", "optuna.db"]),
    ("controller_dir=null", ["controller_dir", "required"]),
    ("controller_dir=afile", ["controller_dir", "controller.pt", "does not exist"]),
]


@pytest.mark.parametrize("args,expect", BENCH_ARGS, ids=[c[0] for c in BENCH_ARGS])
def test_benchmark_bad_argument(tmp_path, files, monkeypatch, capsys, args, expect):
    d = controller_dir(tmp_path / "ctrl")
    code, err = _bench(tmp_path, [f"controller_dir={d}", *args.split()], monkeypatch, capsys)
    assert_refused(code, err, expect, args)
    assert_unchanged(tmp_path, files)
    assert sorted(p.name for p in d.iterdir()) == ["controller.pt", "system.json"]


def test_benchmark_missing_system_json(tmp_path, files, monkeypatch, capsys):
    d = controller_dir(tmp_path / "ctrl")
    (d / "system.json").unlink()
    code, err = _bench(tmp_path, [f"controller_dir={d}"], monkeypatch, capsys)
    assert_refused(code, err, ["controller_dir", "system.json", "does not exist"], "no json")
    assert_unchanged(tmp_path, files)


@pytest.mark.parametrize("signum,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_benchmark_signal_exits_without_traceback(
    tmp_path, files, monkeypatch, capsys, signum, code
):
    """A signal during the benchmark (here: the moment it starts) exits 128 + signum."""
    import time

    from pimpcs.cli import commands

    def run(cfg):
        os.kill(os.getpid(), signum)
        time.sleep(5)  # the handler raises before this ends
        raise AssertionError("not interrupted")

    monkeypatch.setattr(commands, "run_benchmark", run)
    d = controller_dir(tmp_path / "ctrl")
    got, err = _bench(tmp_path, [f"controller_dir={d}"], monkeypatch, capsys)
    assert got == code, err[-1500:]
    assert signal.Signals(signum).name in err and "Traceback" not in err
    assert_unchanged(tmp_path, files)


def test_nonfinite_controller_is_counted_and_warned(tmp_path, caplog):
    """A controller returning NaN in one episode: that episode's state goes non-finite (it
    fails), ``nonfinite_rate`` counts it per scenario and a warning names the scenario."""
    from types import SimpleNamespace

    import numpy as np

    from pimpcs.cli.commands import _nonfinite
    from pimpcs.evaluation.benchmark import load_controller
    from pimpcs.simulation.simulate import SimSettings, simulate
    from pimpcs.systems.planar_quadrotor import QuadrotorParams

    p = QuadrotorParams()
    d = controller_dir(tmp_path / "ctrl", module=NaN)
    policy = load_controller(d, p)  # the probe checks shapes, not values: NaN passes
    policy.reset()
    s0 = np.zeros((4, p.nx))
    roll = simulate(policy, s0, p, SimSettings(steps=5))
    # the simulator saturates the NaN command to an input bound: the states stay finite
    assert policy.nonfinite_rows().tolist() == [True, False, False, False]
    cases = [SimpleNamespace(name="a", s0=s0[:2]), SimpleNamespace(name="b", s0=s0[2:])]
    rolls = [SimpleNamespace(states=roll.states[:2]), SimpleNamespace(states=roll.states[2:])]
    res: dict = {"a": {}, "b": {}}
    with caplog.at_level("WARNING"):
        _nonfinite(res, cases, policy, "controller", rolls, p, 0.05)
    assert res["a"]["nonfinite_rate"] == 0.5 and res["b"]["nonfinite_rate"] == 0.0
    assert res["a"]["success_rate"] <= 0.5 and res["a"]["safe_rate"] <= 0.5  # episode 0 fails
    assert res["a"]["n_episodes"] == 2 and "success_rate" not in res["b"]
    assert "non-finite" in caplog.text and "scenario a" in caplog.text


# ---- python -m pimpcs.data -----------------------------------------------------------------------

DATA = [
    (f"export_dir={PROC}", ["export_dir", PROC, "cannot create files"]),
    (f"export_dir={PROC}/x/y", ["export_dir", PROC]),
    ("export_dir=afile", ["export_dir", "afile", "not a directory"]),
    ("export_dir=afile/sub", ["export_dir", "afile", "not a directory"]),
    (f"export_dir=out cache_dir={PROC}", ["cache_dir", PROC]),
    ("export_dir=out start_states.n=2.5", ["start_states.n", "2.5"]),
    ("start_states.n=3", ["export_dir", "required"]),  # export_dir not given
]


@pytest.mark.parametrize("args,expect", DATA, ids=[c[0] for c in DATA])
def test_data_refuses(tmp_path, files, monkeypatch, capsys, args, expect):
    from pimpcs.cli.commands import data_main

    argv = [*TINY, *args.split()]
    code, err = run_hydra(data_main, "pimpcs.data", argv, tmp_path, monkeypatch, capsys)
    assert_refused(code, err, expect, args)
    assert_unchanged(tmp_path, files)
    assert not (tmp_path / "out").exists()


def test_at_least_40_cases():
    n = len(MAIN) + len(SYS_BAD) + len(PT_BAD) + len(BENCH_ARGS) + len(DATA) + len(REPORT)
    n += len(TUNE) + 4 + 2 + 1 + 1 + 3 + 1  # report args, signals, nonfinite, missing json,
    # checks, the search space's override
    assert n >= 40
