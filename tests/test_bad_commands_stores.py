"""Fault injection for the commands that read a store (``.report``, ``.ui``, ``.tune``) and the
store and path checks themselves, as in tests/test_bad_commands.py: each case exits 2 (130/143
for a signal), names the option or file, prints no traceback and leaves every store and file as
it was."""

from __future__ import annotations

import os
import signal
import sqlite3

import pytest

from tests.refusals import (
    PROC,
    assert_refused,
    assert_unchanged,
    make_files,
    run_argparse,
    sha,
)


@pytest.fixture
def files(tmp_path):
    return make_files(tmp_path)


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
    code, err = run_argparse(main, [*argv, "--out", "rep"], tmp_path, monkeypatch, capsys)
    assert_refused(code, err, expect, argv)
    assert_unchanged(tmp_path, files)
    assert not (tmp_path / "missing.db").exists() and (tmp_path / "empty.db").stat().st_size == 0
    assert not (tmp_path / "rep").exists()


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
    got, err = run_argparse(report_cli.main, argv, tmp_path, monkeypatch, capsys)
    assert got == code and signal.Signals(signum).name in err and "Traceback" not in err, err
    monkeypatch.setattr(tune_cli, "load_existing_study", _signals_itself(signum))
    argv = ["show", "--study", "s", "--storage", "sqlite:///optuna.db"]
    got, err = run_argparse(tune_cli.main, argv, tmp_path, monkeypatch, capsys)
    assert got == code and signal.Signals(signum).name in err and "Traceback" not in err, err
    assert_unchanged(tmp_path, files)
    assert sha(mlflow_store) == before and not (tmp_path / "rep").exists()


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
    code, err = run_argparse(main, argv, tmp_path, monkeypatch, capsys)
    assert_refused(code, err, expect, args)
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
    code, err = run_argparse(main, [*argv, "--port", "1"], tmp_path, monkeypatch, capsys)
    assert_refused(code, err, expect, argv)
    assert_unchanged(tmp_path, files)
    assert not (tmp_path / "missing.db").exists() and not (tmp_path / "mlartifacts").exists()


@pytest.mark.parametrize(
    "which", ["--port", "--optuna-port", "range", "scheme", "server", "--workers"]
)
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
        "--workers": ["--workers", "0"],
    }[which]
    expect = {
        "--port": ["--port", str(busy), "in use"],
        "--optuna-port": ["--optuna-port", str(busy), "in use"],
        "range": ["--port", "70000", "1..65535"],
        "server": ["--tracking-uri", "http://127.0.0.1:1", "did not answer"],
        "scheme": ["--tracking-uri", "file:///tmp/mlruns", "database store"],
        "--workers": ["--workers", "0", ">= 1"],
    }[which]
    try:
        code, err = run_argparse(main, argv, tmp_path, monkeypatch, capsys)
    finally:
        sock.close()
    assert_refused(code, err, expect, argv)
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

    code, err = run_argparse(main, args, tmp_path, monkeypatch, capsys)
    assert_refused(code, err, expect, args)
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
