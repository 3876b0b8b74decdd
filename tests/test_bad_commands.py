"""Fault injection for the other commands: ``.benchmark``, ``.report``, ``.data``, ``.tune`` and
the store/path checks they share with ``python -m pimpcs``.

Each case exits 2 (130/143 for a signal), names the option or file, prints no traceback and
leaves nothing behind: no ``mlflow.db``, no cache entry, no output file, and a foreign SQLite
file (an Optuna study, another program's database) byte-for-byte identical. The commands' entry
points run in this process with ``sys.argv`` set (the CLI's code path without a fresh
interpreter importing torch, CasADi and cvxpy each time), on tiny settings and fail-fast paths.

Unwritable paths are paths that cannot be created, under /proc: these machines run as root, so
``chmod 555`` would not make a directory unwritable.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import sqlite3
import sys

import pytest
import torch

from tests.cli import TINY

PROC = "/proc/pimpcs-no-such-dir"  # cannot be created, even by root


# ---- fixtures: foreign stores and controller folders ---------------------------------------------


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _sqlite(path, tables: dict[str, str]) -> None:
    con = sqlite3.connect(path)
    for name, cols in tables.items():
        con.execute(f"CREATE TABLE {name} ({cols})")
        con.execute(f"INSERT INTO {name} VALUES ({', '.join('1' for _ in cols.split(','))})")
    con.commit()
    con.close()


def make_files(d) -> dict[str, object]:
    """Foreign SQLite files, a corrupt one, an empty one, a plain file and a directory."""
    _sqlite(d / "optuna.db", {"studies": "a, b", "trials": "a, b", "version_info": "a"})
    _sqlite(d / "other.db", {"notes": "a, b"})
    (d / "junk.db").write_bytes(b"this is not an sqlite database at all" * 40)
    (d / "empty.db").write_bytes(b"")
    (d / "afile").write_text("not a directory")
    (d / "adir").mkdir()
    return {f: sha(d / f) for f in ("optuna.db", "other.db", "junk.db", "afile")}


def assert_unchanged(d, before: dict[str, object]) -> None:
    assert {f: sha(d / f) for f in before} == before
    assert not (d / "mlflow.db").exists()
    assert not (d / ".cache").exists()
    assert not (d / "mlartifacts").exists()
    assert [p.name for p in (d / "adir").iterdir()] == []


class Zero(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.zeros(s.shape[0], 2, dtype=s.dtype)


class Raises(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        raise RuntimeError("controller exploded")


class Three(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.zeros(s.shape[0], 3, dtype=s.dtype)


class Flat(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.zeros(s.shape[0], dtype=s.dtype)


class NaN(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        u = torch.zeros(s.shape[0], 2, dtype=s.dtype)
        u[0, 0] = float("nan")  # episode 0 only
        return u


def controller_dir(d, module=Zero, pt: bytes | None = None, sysjson: str | None = None):
    from pimpcs.systems.planar_quadrotor import QuadrotorParams

    d.mkdir()
    if pt is None:
        torch.jit.save(torch.jit.script(module()), str(d / "controller.pt"))
    else:
        (d / "controller.pt").write_bytes(pt)
    QuadrotorParams().write_system_json(d / "system.json")
    if sysjson is not None:
        (d / "system.json").write_text(sysjson)
    return d


def _sysjson(**change) -> str:
    from pimpcs.systems.planar_quadrotor import QuadrotorParams

    d = QuadrotorParams().system_dict()
    for k, v in change.items():
        if k == "params":
            d["params"] = d["params"] | v
        elif v is None:
            d.pop(k)
        else:
            d[k] = v
    return json.dumps(d)


def _eager_pt() -> bytes:
    import io

    b = io.BytesIO()
    torch.save(Zero().state_dict() | {"w": torch.zeros(2)}, b)
    return b.getvalue()


# ---- running the commands in this process --------------------------------------------------------


def _hydra(entry, prog: str, args: list[str], cwd, monkeypatch, capsys) -> tuple[int, str]:
    from hydra.core.global_hydra import GlobalHydra

    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", [prog, *args])
    GlobalHydra.instance().clear()
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        entry()
    return e.value.code, capsys.readouterr().err


def _argparse(entry, args: list[str], cwd, monkeypatch, capsys) -> tuple[int, str]:
    monkeypatch.chdir(cwd)
    capsys.readouterr()
    try:
        code = entry(args)
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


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

    code, err = _hydra(main, "pimpcs", [*TINY, *override.split()], tmp_path, monkeypatch, capsys)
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
        code, err = _hydra(entry, name, [*TINY, *ray, *extra], tmp_path, monkeypatch, capsys)
        _assert_refused(code, err, ["ray_address", "127.0.0.1:1", "no Ray cluster"], name)
        assert_unchanged(tmp_path, files)
        assert not (tmp_path / "out").exists()


# ---- python -m pimpcs.benchmark ------------------------------------------------------------------

SYS_BAD = {
    "truncated": ('{"model": "planar_quad', ["system.json", "not valid JSON"]),
    "empty": ("", ["system.json", "not valid JSON"]),
    "list": ("[1, 2]", ["system.json", "JSON object"]),
    "other_system": (_sysjson(model="cartpole"), ["system.json", "cartpole", "dynamics="]),
    "no_K": (_sysjson(K=None), ["system.json", "missing key 'K'"]),
    "params_text": (_sysjson(params={"m": "heavy"}), ["system.json", "params.m", "not numeric"]),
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

    return _hydra(benchmark_main, "pimpcs.benchmark", [*TINY, *args], tmp_path, monkeypatch, capsys)


def _assert_refused(code, err, expect, what):
    assert code == 2, (what, code, err[-1500:])
    for e in expect:
        assert e in err, (what, e, err[-1500:])
    assert "Traceback" not in err


@pytest.mark.parametrize("case", sorted(SYS_BAD))
def test_benchmark_bad_system_json(tmp_path, files, monkeypatch, capsys, case):
    text, expect = SYS_BAD[case]
    d = controller_dir(tmp_path / "ctrl", sysjson=text)
    code, err = _bench(tmp_path, [f"controller_dir={d}"], monkeypatch, capsys)
    _assert_refused(code, err, expect, case)
    assert_unchanged(tmp_path, files)
    assert sorted(p.name for p in d.iterdir()) == ["controller.pt", "system.json"]


@pytest.mark.parametrize("case", sorted(PT_BAD))
def test_benchmark_bad_controller(tmp_path, files, monkeypatch, capsys, case):
    module, pt, expect = PT_BAD[case]
    pt = _eager_pt() if pt == "eager" else pt
    d = controller_dir(tmp_path / "ctrl", module=module or Zero, pt=pt)
    code, err = _bench(tmp_path, [f"controller_dir={d}"], monkeypatch, capsys)
    _assert_refused(code, err, expect, case)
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
    _assert_refused(code, err, expect, args)
    assert_unchanged(tmp_path, files)
    assert sorted(p.name for p in d.iterdir()) == ["controller.pt", "system.json"]


def test_benchmark_missing_system_json(tmp_path, files, monkeypatch, capsys):
    d = controller_dir(tmp_path / "ctrl")
    (d / "system.json").unlink()
    code, err = _bench(tmp_path, [f"controller_dir={d}"], monkeypatch, capsys)
    _assert_refused(code, err, ["controller_dir", "system.json", "does not exist"], "no json")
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


def _signals_itself(signum):
    def run(*args, **kwargs):
        import time

        os.kill(os.getpid(), signum)
        time.sleep(5)  # the handler raises before this ends
        raise AssertionError("not interrupted")

    return run


@pytest.mark.parametrize("signum,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_report_and_tune_signal_exits_without_traceback(
    tmp_path, files, mlflow_store, monkeypatch, capsys, signum, code
):
    """A signal while the report reads the store, or while ``tune show`` loads the study:
    128 + signum, the signal's name, no traceback, the store unchanged."""
    from pimpcs.cli import report as report_cli
    from pimpcs.cli import tune as tune_cli

    before = sha(mlflow_store)
    monkeypatch.setattr(report_cli, "build_report", _signals_itself(signum))
    argv = ["--tracking-uri", f"sqlite:///{mlflow_store}", "--out", "rep"]
    got, err = _argparse(report_cli.main, argv, tmp_path, monkeypatch, capsys)
    assert got == code and signal.Signals(signum).name in err and "Traceback" not in err, err
    monkeypatch.setattr(tune_cli, "load_existing_study", _signals_itself(signum))
    argv = ["show", "--study", "s", "--storage", "sqlite:///optuna.db"]
    got, err = _argparse(tune_cli.main, argv, tmp_path, monkeypatch, capsys)
    assert got == code and signal.Signals(signum).name in err and "Traceback" not in err, err
    assert_unchanged(tmp_path, files)
    assert sha(mlflow_store) == before and not (tmp_path / "rep").exists()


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
    code, err = _hydra(data_main, "pimpcs.data", argv, tmp_path, monkeypatch, capsys)
    _assert_refused(code, err, expect, args)
    assert_unchanged(tmp_path, files)
    assert not (tmp_path / "out").exists()


# ---- python -m pimpcs.report ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def mlflow_store(tmp_path_factory):
    """An MLflow store with one experiment and no sweep."""
    from pimpcs.tracking.store import ensure_experiment

    d = tmp_path_factory.mktemp("store")
    ensure_experiment(f"sqlite:///{d / 'mlflow.db'}", "ablation")
    return d / "mlflow.db"


REPORT = [
    (["--tracking-uri", "sqlite:///optuna.db"], ["--tracking-uri", "optuna.db", "studies"]),
    (["--tracking-uri", "sqlite:///other.db"], ["--tracking-uri", "other.db", "notes"]),
    (["--tracking-uri", "sqlite:///junk.db"], ["--tracking-uri", "not an SQLite database"]),
    (["--tracking-uri", "sqlite:///empty.db"], ["--tracking-uri", "empty.db", "empty"]),
    (["--tracking-uri", "sqlite:///missing.db"], ["--tracking-uri", "missing.db", "no such file"]),
    (["--tracking-uri", "sqlite:///adir"], ["--tracking-uri", "adir", "not a file"]),
    ([], ["--tracking-uri", "mlflow.db", "no such file"]),  # the default: ./mlflow.db
]


@pytest.mark.parametrize("args", REPORT, ids=[" ".join(c[0]) or "default" for c in REPORT])
def test_report_refuses_store(tmp_path, files, monkeypatch, capsys, args):
    from pimpcs.cli.report import main

    argv, expect = args
    code, err = _argparse(main, [*argv, "--out", "rep"], tmp_path, monkeypatch, capsys)
    _assert_refused(code, err, expect, argv)
    assert_unchanged(tmp_path, files)
    assert not (tmp_path / "missing.db").exists() and (tmp_path / "empty.db").stat().st_size == 0
    assert not (tmp_path / "rep").exists()


@pytest.mark.parametrize(
    "args,expect",
    [
        (["--experiment", "nope"], ["nope", "no experiment"]),
        (["--experiment", "ablation"], ["ablation", "no sweep"]),
        (["--out", "afile"], ["--out", "afile", "not a directory"]),
        (["--out", f"{PROC}/rep"], ["--out", PROC, "cannot create files"]),
    ],
)
def test_report_bad_argument(tmp_path, files, mlflow_store, monkeypatch, capsys, args, expect):
    from pimpcs.cli.report import main

    before = sha(mlflow_store)
    argv = ["--tracking-uri", f"sqlite:///{mlflow_store}", *args]
    if "--out" not in args:
        argv += ["--out", "rep"]
    code, err = _argparse(main, argv, tmp_path, monkeypatch, capsys)
    _assert_refused(code, err, expect, args)
    assert_unchanged(tmp_path, files)
    assert not (tmp_path / "rep").exists() and sha(mlflow_store) == before


# ---- python -m pimpcs.ui -------------------------------------------------------------------------


def _listening() -> tuple[object, int]:
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s, s.getsockname()[1]


@pytest.mark.parametrize("args", REPORT[:6], ids=[" ".join(c[0]) for c in REPORT[:6]])
def test_ui_refuses_store(tmp_path, files, monkeypatch, capsys, args):
    """The UI serves an MLflow store only: never one it would create or add tables to."""
    from pimpcs.cli.ui import main

    argv, expect = args
    code, err = _argparse(main, [*argv, "--port", "1"], tmp_path, monkeypatch, capsys)
    _assert_refused(code, err, expect, argv)
    assert_unchanged(tmp_path, files)
    assert not (tmp_path / "missing.db").exists() and not (tmp_path / "mlartifacts").exists()


@pytest.mark.parametrize("which", ["--port", "--optuna-port", "range", "scheme", "server"])
def test_ui_bad_argument(tmp_path, files, mlflow_store, monkeypatch, capsys, which):
    """A port in use (a listening socket on 127.0.0.1) or out of range, a URI that is no store,
    or a tracking server that does not answer (a closed port) is refused before any server
    starts."""
    from pimpcs.cli.ui import main

    sock, busy = _listening()
    before = sha(mlflow_store)
    argv = ["--tracking-uri", f"sqlite:///{mlflow_store}"]
    argv += {
        "--port": ["--port", str(busy)],
        "--optuna-port": ["--optuna-storage", "sqlite:///optuna.db", "--optuna-port", str(busy)],
        "range": ["--port", "70000"],
        "server": ["--tracking-uri", "http://127.0.0.1:1"],
        "scheme": ["--tracking-uri", "file:///tmp/mlruns"],
    }[which]
    expect = {
        "--port": ["--port", str(busy), "in use"],
        "--optuna-port": ["--optuna-port", str(busy), "in use"],
        "range": ["--port", "70000", "1..65535"],
        "server": ["--tracking-uri", "http://127.0.0.1:1", "did not answer"],
        "scheme": ["--tracking-uri", "file:///tmp/mlruns", "database store"],
    }[which]
    try:
        code, err = _argparse(main, argv, tmp_path, monkeypatch, capsys)
    finally:
        sock.close()
    _assert_refused(code, err, expect, argv)
    assert_unchanged(tmp_path, files)
    assert sha(mlflow_store) == before


# ---- python -m pimpcs.tune -----------------------------------------------------------------------

TUNE = [
    (["show", "--study", "s", "--storage", "sqlite:///other.db"], ["--storage", "not an Optuna"]),
    (["show", "--study", "s", "--storage", "sqlite:///junk.db"], ["--storage", "not an SQLite"]),
    (["show", "--study", "s", "--storage", "sqlite:///missing.db"], ["--storage", "no such file"]),
    (["export", "--study", "s", "--base", "no99"], ["--base", "no99", "no7"]),
    (["export", "--study", "s", "--out", "adir"], ["--out", "adir", "is a directory"]),
    (["export", "--study", "s", "--out", f"{PROC}/t.yaml"], ["--out", "cannot create files"]),
    (["export", "--study", "s", "--out", "afile/t.yaml"], ["--out", "not a directory"]),
    (["export", "--study", "s", "--storage", "sqlite:///other.db"], ["--storage", "not an Optuna"]),
]


@pytest.mark.parametrize("args,expect", TUNE, ids=[" ".join(c[0]) for c in TUNE])
def test_tune_refuses(tmp_path, files, monkeypatch, capsys, args, expect):
    from pimpcs.cli.tune import main

    code, err = _argparse(main, args, tmp_path, monkeypatch, capsys)
    _assert_refused(code, err, expect, args)
    assert_unchanged(tmp_path, files)
    assert not (tmp_path / "missing.db").exists() and not (tmp_path / "tuned").exists()


# ---- the store and path checks themselves --------------------------------------------------------


def test_ensure_experiment_never_touches_a_foreign_store(tmp_path, files):
    from pimpcs.tracking.store import ForeignStore, ensure_experiment

    for f in ("optuna.db", "other.db", "junk.db"):
        with pytest.raises(ForeignStore, match="tracking.uri"):
            ensure_experiment(f"sqlite:///{tmp_path / f}", "pimpcs")
    assert_unchanged(tmp_path, files)
    assert not list(tmp_path.glob("*.lock"))


def test_check_store_accepts_new_empty_and_mlflow(tmp_path, mlflow_store):
    from pimpcs.tracking.store import ForeignStore, check_store

    (tmp_path / "empty.db").write_bytes(b"")
    sqlite3.connect(tmp_path / "tables0.db").close()  # an SQLite file with no tables yet
    for f in ("new.db", "empty.db", "tables0.db"):
        check_store(f"sqlite:///{tmp_path / f}")
    check_store(f"sqlite:///{mlflow_store}", must_exist=True)
    check_store("http://127.0.0.1:9")  # a server decides (a closed local port: never reached)
    with pytest.raises(ForeignStore, match="no such file"):
        check_store(f"sqlite:///{tmp_path / 'new.db'}", must_exist=True)
    assert not (tmp_path / "new.db").exists()


def test_writable_dir_leaves_nothing_behind(tmp_path):
    from pimpcs.config import ConfigError, writable_dir, writable_file

    d = writable_dir("cache_dir", str(tmp_path / "a" / "b" / "c"))
    assert d == tmp_path / "a" / "b" / "c" and not (tmp_path / "a").exists()
    with pytest.raises(ConfigError, match="cache_dir.*cannot create files"):
        writable_dir("cache_dir", f"{PROC}/x")
    (tmp_path / "f").write_text("x")
    with pytest.raises(ConfigError, match="out.*is a directory"):
        writable_file("out", str(tmp_path))
    with pytest.raises(ConfigError, match="out.*not a directory"):
        writable_file("out", str(tmp_path / "f" / "b.json"))
    assert writable_file("out", str(tmp_path / "new" / "b.json")) == tmp_path / "new" / "b.json"
    assert not (tmp_path / "new").exists()


def test_an_override_the_search_space_also_sets_is_refused(tmp_path):
    """``+sweep=tune -m train.epochs=10``: the study would replace train.epochs in every trial
    (its dimension ``epochs``): exit 2 naming the override and the dimension, before any study
    or run exists. Unit: the overrides of space keys, by hand."""
    from pimpcs.plugins.tuning.space import overridden_dimensions
    from tests.cli import run_cli

    space = {"epochs": {"key": "train.epochs"}, "w2": {"key": "weights.w2"}}
    args = ["+sweep=tune", "train.epochs=10", "++weights.w2=3", "seed=1", "hydra.sweeper.x=1"]
    got = overridden_dimensions(space, args)
    assert len(got) == 2 and "'epochs'" in got[0] and "'w2'" in got[1]
    r = run_cli(["+sweep=tune", "-m", "train.epochs=10", "hydra.sweeper.n_trials=1"], tmp_path)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "train.epochs=10" in r.stderr and "'epochs'" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "optuna.db").exists() and not (tmp_path / "mlflow.db").exists()


def test_at_least_40_cases():
    n = len(MAIN) + len(SYS_BAD) + len(PT_BAD) + len(BENCH_ARGS) + len(DATA) + len(REPORT)
    n += len(TUNE) + 4 + 2 + 1 + 1 + 3 + 1  # report args, signals, nonfinite, missing json,
    # checks, the search space's override
    assert n >= 40
