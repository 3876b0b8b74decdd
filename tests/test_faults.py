"""Issue 45's fault suite: a careless user's inputs, across the commands, each refused at start.

Every case asserts the exit code, the message (the key or option, the value, what is valid),
no traceback on the console, and that nothing was written or changed: no MLflow store, no cache
entry, no output, and every file the user had byte for byte as it was. The commands run in this
process with ``sys.argv`` set (tests/refusals.py's helpers), on tiny settings; each case fails
before any simulation.
"""

from __future__ import annotations

import os
import sqlite3

import pytest

from tests.cli import TINY
from tests.refusals import (
    PROC,
    assert_refused,
    assert_unchanged,
    controller_dir,
    make_files,
    run_argparse,
    run_hydra,
    sha,
    sysjson_with,
)


@pytest.fixture
def files(tmp_path):
    return make_files(tmp_path)


def _tree(d) -> dict[str, str]:
    """Every file under ``d`` and its hash: 'nothing changed' is this, equal before and after."""
    return {
        str(p.relative_to(d)): sha(p)
        for p in sorted(d.rglob("*"))
        if p.is_file() and "outputs" not in p.parts
    }


def _main(tmp_path, args, monkeypatch, capsys):
    from pimpcs.cli.main import main

    return run_hydra(main, "pimpcs", args, tmp_path, monkeypatch, capsys)


NO_START = [a for a in TINY if not a.startswith("start_states")]

# ---- python -m pimpcs: settings that make the run meaningless, checked before any work --------

MAIN = [
    # an untrained network logged as FINISHED
    ("weights.w1=0 weights.w2=0 weights.w3=0 weights.w4=0", ["w1=0", "w2=0", "untrained"]),
    ("controller=no1 weights.w1=0", ["w1=0", "loss_set=l1 ", "weight > 0"]),
    ("controller=no2 weights.w1=0 weights.w2=0", ["w1=0, w2=0", "untrained"]),
    # a parent run that does not exist
    ("tracking.parent_run_id=0123456789abcdef", ["tracking.parent_run_id", "0123456789abcdef"]),
    # misspelt top-level keys (Hydra's + adds any key)
    ("+sed=3", ["'sed'", "did you mean seed"]),
    ("+n_job=1", ["'n_job'", "n_jobs"]),
    ("+trian.epochs=3", ["'trian'", "train"]),
    ("+wieghts.w1=2", ["'wieghts'", "weights"]),
    # empty paths: the launch directory would fill up
    ("cache_dir=", ["cache_dir=''", "empty path"]),
    # integers that overflow, sizes that cannot be allocated
    ("seed=99999999999", ["seed=99999999999", "<= 2.14748e+09"]),
    ("seed=-1", ["seed=-1", ">= 0"]),
    ("n_jobs=0", ["n_jobs=0", ">= 1"]),
    ("n_jobs=100000", ["n_jobs=100000", "<= 1024"]),
    ("model.hidden=10000000", ["model.hidden=10000000", "<= 65536"]),
    ("model.depth=1000", ["model.depth=1000", "<= 64"]),
    ("model.hidden=60000 model.depth=60", ["model.hidden=60000", "GiB", "smaller network"]),
    ("start_states.n=100000000", ["start_states.n=100000000", "<= 100000"]),
    # an empty training split (it was "loss became nan" after D was built)
    ("train.val_fraction=0.9", ["train.val_fraction=0.9", "leaving none to train on"]),
    ("train.val_fraction=0.84", ["train.val_fraction=0.84", "3 of D's 3", "leaving none"]),
    # a tracking server that does not answer: MLflow would retry for minutes
    ("tracking.uri=http://127.0.0.1:1", ["tracking.uri", "127.0.0.1:1", "no tracking server"]),
    # a registered model name MLflow refuses after the whole pipeline
    ("tracking.register_model=a/b", ["tracking.register_model='a/b'", "'/'"]),
    ("tracking.register_model=a:b", ["tracking.register_model='a:b'", "':'"]),
    (f"tracking.register_model={'m' * 300}", ["tracking.register_model", "at most 256"]),
    # unresolved interpolations: one line naming the key
    ("run_name=${nope}", ["run_name", "nope"]),
    ("tracking.experiment=${oops.x}", ["tracking.experiment", "oops"]),
    # an explicit backend that cannot be honoured
    ("expert.backend=generated expert.solver=ipopt", ["expert.backend=generated", "ipopt"]),
    ("expert.backend=generated expert.solver=fatrop", ["expert.backend=generated", "fatrop"]),
    # Hydra's own folders and launcher, before Hydra acts on them
    (f"hydra.run.dir={PROC}/run", ["hydra.run.dir", PROC, "cannot create files"]),
    ("hydra.run.dir=afile/run", ["hydra.run.dir", "afile", "not a directory"]),
    ("hydra.run.dir=.cache/pimpcs/r", ["hydra.run.dir", "the store of cache_dir"]),
    ("hydra.run.dir=mlartifacts/r", ["hydra.run.dir", "the store of tracking.uri"]),
]


@pytest.mark.parametrize("override,expect", MAIN, ids=[c[0][:60] for c in MAIN])
def test_main_run_refuses_at_start(tmp_path, files, monkeypatch, capsys, override, expect):
    code, err = _main(tmp_path, [*TINY, *override.split()], monkeypatch, capsys)
    assert_refused(code, err, expect, override)
    assert len(err.strip().splitlines()) == 1, err  # one line
    assert_unchanged(tmp_path, files)


def test_a_huge_start_grid_is_counted_not_allocated(tmp_path, files, monkeypatch, capsys):
    # numpy would be asked for ~150e9 x 6 doubles at config time
    args = [*NO_START, "start_states=grid", "start_states.spacing=0.00001"]
    code, err = _main(tmp_path, args, monkeypatch, capsys)
    assert_refused(code, err, ["start_states.spacing=1e-05", "starts", "larger spacing"], args)
    assert_unchanged(tmp_path, files)


def test_an_explicit_generated_backend_without_a_compiler(tmp_path, files, monkeypatch, capsys):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    args = [*TINY[:-1], "expert.backend=generated"]
    code, err = _main(tmp_path, args, monkeypatch, capsys)
    assert_refused(code, err, ["expert.backend=generated", "/nonexistent/cc", "auto"], args)
    assert_unchanged(tmp_path, files)


def test_a_parent_run_missing_from_an_existing_store(tmp_path, files, monkeypatch, capsys):
    from pimpcs.tracking.store import ensure_experiment

    store = tmp_path / "s" / "mlflow.db"
    store.parent.mkdir()
    ensure_experiment(f"sqlite:///{store}", "pimpcs")
    before = _tree(store.parent)
    args = [*TINY, f"tracking.uri=sqlite:///{store}", "tracking.parent_run_id=feedface"]
    code, err = _main(tmp_path, args, monkeypatch, capsys)
    assert_refused(code, err, ["tracking.parent_run_id='feedface'", "no such"], args)
    assert _tree(store.parent) == before


@pytest.mark.parametrize("group", ["rollouts", "lyapunov", "kernels"])
def test_a_cache_whose_folders_are_files(tmp_path, files, monkeypatch, capsys, group):
    cache = tmp_path / "c"
    cache.mkdir()
    (cache / group).write_text("not a folder")
    before = _tree(cache)
    code, err = _main(tmp_path, [*TINY, f"cache_dir={cache}"], monkeypatch, capsys)
    assert_refused(code, err, ["cache_dir", group, "not a pimpcs cache"], group)
    assert _tree(cache) == before
    assert_unchanged(tmp_path, files)


@pytest.mark.parametrize(
    "override,expect",
    [
        ("hydra.launcher.n_jobs=0", ["hydra.launcher.n_jobs=0", ">= 1"]),
        ("hydra.launcher.n_jobs=-5", ["hydra.launcher.n_jobs=-5", ">= 1"]),
        (f"hydra.sweep.dir={PROC}/sweep", ["hydra.sweep.dir", PROC]),
    ],
)
def test_a_sweep_refuses_its_launcher_and_folder(
    tmp_path, files, monkeypatch, capsys, override, expect
):
    args = ["-m", *TINY, "seed=0,1", "hydra/launcher=joblib", override]
    code, err = _main(tmp_path, args, monkeypatch, capsys)
    assert_refused(code, err, expect, override)
    assert_unchanged(tmp_path, files)
    assert not (tmp_path / "multirun").exists()


# ---- the tuning sweeper: a foreign SQLite file is never adopted -----------------------------


@pytest.mark.parametrize(
    "db,expect",
    [
        ("other.db", ["hydra.sweeper.storage", "other.db", "notes", "not an Optuna storage"]),
        ("junk.db", ["hydra.sweeper.storage", "junk.db", "not an SQLite database"]),
        ("adir", ["hydra.sweeper.storage", "adir", "not a file"]),
        ("mlflow-store", ["hydra.sweeper.storage", "MLflow store of tracking.uri"]),
    ],
)
def test_the_tuning_sweeper_refuses_a_foreign_storage(
    tmp_path, files, monkeypatch, capsys, db, expect
):
    from tests.cli import TINY_SPACE, TINY_TUNE

    extra = []
    if db == "mlflow-store":  # the study's storage onto the run's own MLflow store
        db = "both.db"
        extra = [f"tracking.uri=sqlite:///{tmp_path / db}"]
    args = ["-m", "+sweep=tune", *TINY_TUNE, *TINY_SPACE, f"hydra.sweeper.storage=sqlite:///{db}",
            "hydra.sweeper.n_trials=1", *extra]  # fmt: skip
    code, err = _main(tmp_path, args, monkeypatch, capsys)
    assert_refused(code, err, expect, db)
    assert_unchanged(tmp_path, files)  # other.db, junk.db byte for byte; no mlflow.db
    assert not (tmp_path / "both.db").exists()


# ---- python -m pimpcs.benchmark: out= never onto the controller or a store --------------------


def _bench(tmp_path, args, monkeypatch, capsys):
    from pimpcs.cli.commands import benchmark_main

    return run_hydra(
        benchmark_main, "pimpcs.benchmark", [*TINY, *args], tmp_path, monkeypatch, capsys
    )


@pytest.mark.parametrize(
    "out,expect",
    [
        ("ctrl/controller.pt", ["out='ctrl/controller.pt'", "controller_dir"]),
        ("ctrl/system.json", ["out='ctrl/system.json'", "controller_dir"]),
        ("ctrl/controller.c", ["out='ctrl/controller.c'", "controller_dir"]),
        ("link.json", ["out='link.json'", "controller.pt", "controller_dir"]),
        ("hard.json", ["out='hard.json'", "controller_dir"]),
        ("mlflow.db", ["out='mlflow.db'", "tracking.uri"]),
        ("mlflow.db-wal", ["out='mlflow.db-wal'", "tracking.uri"]),
        ("mlartifacts/1/b.json", ["out='mlartifacts/1/b.json'", "tracking.uri"]),
        (".cache/pimpcs/rollouts/b.json", ["cache_dir"]),
        ("optuna.db/x", ["out", "optuna.db"]),
    ],
)
def test_benchmark_out_never_overwrites_what_it_reads(tmp_path, monkeypatch, capsys, out, expect):
    d = controller_dir(tmp_path / "ctrl")
    (d / "controller.c").write_text("/* the user's export */")
    (tmp_path / "link.json").symlink_to(d / "controller.pt")
    os.link(d / "system.json", tmp_path / "hard.json")
    (tmp_path / "mlflow.db").write_bytes(b"")  # the default store
    (tmp_path / "mlartifacts" / "1").mkdir(parents=True)
    (tmp_path / ".cache" / "pimpcs" / "rollouts").mkdir(parents=True)
    with sqlite3.connect(tmp_path / "optuna.db") as con:
        con.execute("CREATE TABLE studies (a)")
    con.close()
    before = _tree(tmp_path)
    code, err = _bench(tmp_path, [f"controller_dir={d}", f"out={out}"], monkeypatch, capsys)
    assert_refused(code, err, expect, out)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize(
    "change,expect",
    [
        ({"nx": 7}, ["system.json", "nx=7", "nx=6"]),
        ({"nu": 3}, ["system.json", "nu=3"]),
        ({"state": ["a", "b", "c", "d", "e", "f"]}, ["system.json", "state=", "another state"]),
        ({"observer": 3}, ["system.json", "'observer' must be an object", "int"]),
        ({"observer": "kalman"}, ["system.json", "'observer' must be an object", "str"]),
    ],
)
def test_benchmark_system_json_that_disagrees(tmp_path, files, monkeypatch, capsys, change, expect):
    d = controller_dir(tmp_path / "ctrl", sysjson=sysjson_with(**change))
    code, err = _bench(tmp_path, [f"controller_dir={d}"], monkeypatch, capsys)
    assert_refused(code, err, expect, change)
    assert_unchanged(tmp_path, files)
    assert not (d / "benchmark.json").exists()


# ---- python -m pimpcs.data, python -m pimpcs.experts ------------------------------------------


@pytest.mark.parametrize(
    "args,expect",
    [
        (["export_dir="], ["export_dir=''", "empty path"]),
        (["export_dir=mlartifacts/x"], ["export_dir='mlartifacts/x'", "tracking.uri"]),
        (["export_dir=c/rollouts", "cache_dir=c"], ["export_dir='c/rollouts'", "cache_dir"]),
    ],
)
def test_data_export_never_lands_in_a_store(tmp_path, files, monkeypatch, capsys, args, expect):
    from pimpcs.cli.commands import data_main

    (tmp_path / "mlartifacts").mkdir()
    (tmp_path / "c" / "rollouts").mkdir(parents=True)
    before = _tree(tmp_path)
    code, err = run_hydra(data_main, "pimpcs.data", [*TINY, *args], tmp_path, monkeypatch, capsys)
    assert_refused(code, err, expect, args)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize(
    "out,expect",
    [
        ("mlflow.db", ["out='mlflow.db'", "tracking.uri"]),
        ("mlartifacts/e.json", ["out='mlartifacts/e.json'", "tracking.uri"]),
    ],
)
def test_experts_out_never_onto_a_store(tmp_path, monkeypatch, capsys, out, expect):
    from pimpcs.cli.experts import main

    (tmp_path / "mlflow.db").write_bytes(b"")
    (tmp_path / "mlartifacts").mkdir()
    before = _tree(tmp_path)
    code, err = run_hydra(
        main, "pimpcs.experts", [*TINY, f"out={out}"], tmp_path, monkeypatch, capsys
    )
    assert_refused(code, err, expect, out)
    assert _tree(tmp_path) == before


# ---- python -m pimpcs.report: an unknown --by tag, --out into the store ----------------------


@pytest.fixture
def sweep_store(tmp_path):
    import mlflow

    d = tmp_path / "store"
    d.mkdir()
    uri = f"sqlite:///{d / 'mlflow.db'}"
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("ablation", artifact_location=str(d / "mlartifacts"))
    client.create_run(exp, tags={"sweep_id": "s1", "role": "sweep_parent"})
    run = client.create_run(exp, tags={"sweep_id": "s1", "controller": "1", "seed": "0"})
    client.log_metric(run.info.run_id, "success_rate", 1.0)
    client.set_terminated(run.info.run_id, "FINISHED")
    (d / "mlartifacts").mkdir(exist_ok=True)
    return d


@pytest.mark.parametrize(
    "extra,expect",
    [
        (["--by", "celll"], ["--by='celll'", "no run of sweep s1", "controller, seed"]),
        (["--out", "store/mlartifacts/r"], ["--out", "mlartifacts", "--tracking-uri"]),
        (["--out", "store/mlflow.db"], ["--out", "not a directory"]),
    ],
)
def test_report_refuses(tmp_path, sweep_store, monkeypatch, capsys, extra, expect):
    from pimpcs.cli.report import main

    before = _tree(sweep_store)
    argv = ["--tracking-uri", f"sqlite:///{sweep_store / 'mlflow.db'}", "--no-log", *extra]
    if "--out" not in extra:
        argv += ["--out", "rep"]
    code, err = run_argparse(main, argv, tmp_path, monkeypatch, capsys)
    assert_refused(code, err, expect, extra)
    assert _tree(sweep_store) == before
    assert not (tmp_path / "rep").exists()


# ---- python -m pimpcs.ui: the study storage it would hand optuna-dashboard ------------------


@pytest.mark.parametrize(
    "storage,expect",
    [
        ("sqlite:///other.db", ["--optuna-storage", "other.db", "notes"]),
        ("sqlite:///junk.db", ["--optuna-storage", "not an SQLite database"]),
        ("sqlite:///missing.db", ["--optuna-storage", "missing.db", "holds no study"]),
        ("sqlite:///empty.db", ["--optuna-storage", "empty.db", "holds no study"]),
    ],
)
def test_ui_refuses_a_foreign_study_storage(tmp_path, files, monkeypatch, capsys, storage, expect):
    from pimpcs.cli.ui import main
    from pimpcs.tracking.store import ensure_experiment

    store = tmp_path / "s" / "mlflow.db"
    store.parent.mkdir()
    ensure_experiment(f"sqlite:///{store}", "pimpcs")
    argv = ["--tracking-uri", f"sqlite:///{store}", "--optuna-storage", storage, "--port", "1"]
    code, err = run_argparse(main, argv, tmp_path, monkeypatch, capsys)
    assert_refused(code, err, expect, storage)
    assert_unchanged(tmp_path, files)
    assert not (tmp_path / "missing.db").exists()


# ---- no traceback from any command: the top-level handlers -----------------------------------


def test_an_unexpected_error_is_one_line_and_a_log_file(tmp_path, files, monkeypatch, capsys):
    import pimpcs.cli.main as cli_main

    def boom(*a, **k):
        raise RuntimeError("an internal failure\nwith a second line")

    monkeypatch.setattr(cli_main, "run_tracked", boom)
    code, err = _main(tmp_path, [*TINY, "train.epochs=1"], monkeypatch, capsys)
    assert code == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "pimpcs: unexpected error: RuntimeError: an internal failure" in lines[0]
    assert "train.epochs=1" in lines[0]  # the input
    log = lines[0].split("the traceback is in ", 1)[1].split(";")[0]
    with open(log) as fh:
        text = fh.read()
    assert "Traceback" in text and "an internal failure" in text and "boom" in text


def test_an_unexpected_error_of_an_argparse_command(tmp_path, monkeypatch, capsys):
    import pimpcs.cli.tune as tune

    def boom(*a, **k):
        raise KeyError("internal")

    monkeypatch.setattr(tune, "load_existing_study", boom)
    with sqlite3.connect(tmp_path / "optuna.db") as con:
        for t in ("studies", "trials", "version_info"):
            con.execute(f"CREATE TABLE {t} (a)")
    con.close()
    code, err = run_argparse(tune.main, ["show", "--study", "x"], tmp_path, monkeypatch, capsys)
    assert code == 1 and "Traceback" not in err, err
    assert "pimpcs.tune show: unexpected error: KeyError" in err
    log = err.split("the traceback is in ", 1)[1].split(";")[0]
    try:
        with open(log) as fh:
            assert "Traceback" in fh.read()
    finally:
        os.unlink(log)
