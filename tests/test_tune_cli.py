"""``python -m pimpcs.tune show/export`` look-ups through the real command line.

A failed look-up must exit 2 with one line naming the option, the value and what is valid, and
create nothing: no ``./optuna.db`` (opening a missing SQLite file creates it), no tables in a
database that is not Optuna's, no file in the source tree. The study is a real SQLite file with
a few told trials; no training is needed.
"""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import optuna
import pytest

from tests.cli import run_cli

ROOT = Path(__file__).resolve().parent.parent
SOURCE_EXPERIMENTS = ROOT / "conf" / "experiment"
STUDY = "cli-probe"  # unique: a tuned_cli-probe.yaml in the source tree can only come from here
DISTS = {
    "model.hidden": optuna.distributions.IntDistribution(6, 24),
    "weights.w2": optuna.distributions.FloatDistribution(1.0, 1e4, log=True),
}


@pytest.fixture(scope="module")
def storage(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``optuna.db`` with study ``cli-probe`` (trials 0, 1 COMPLETE, 2 FAIL, 3 RUNNING) and an
    empty study ``empty``; ``plain.db``, an SQLite file that is not Optuna's."""
    d = tmp_path_factory.mktemp("studies")
    db = d / "optuna.db"
    study = optuna.create_study(
        study_name=STUDY, storage=f"sqlite:///{db}", directions=["maximize", "maximize"]
    )
    for hidden, values in ((8, [1.0, 0.5]), (12, [0.5, 1.0]), (16, None), (20, None)):
        study.enqueue_trial({"model.hidden": hidden, "weights.w2": 10.0})
        t = study.ask(DISTS)
        t.set_user_attr("mlflow_run_id", f"run{hidden}")  # what pimpcs's sweeper records
        if values is not None:
            study.tell(t, values)
        elif hidden == 16:
            study.tell(t, state=optuna.trial.TrialState.FAIL)
        # hidden 20: left RUNNING
    optuna.create_study(study_name="empty", storage=f"sqlite:///{db}")
    other = optuna.create_study(study_name="other-program", storage=f"sqlite:///{db}")
    other.enqueue_trial({"x": 0.5})
    other.tell(other.ask({"x": optuna.distributions.FloatDistribution(0, 1)}), 1.0)
    with sqlite3.connect(d / "plain.db") as con:
        con.execute("CREATE TABLE runs (id INTEGER)")
    con.close()
    return d


def _tree(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _source_experiments() -> set[str]:
    return {p.name for p in SOURCE_EXPERIMENTS.iterdir()}


# (id, argv with {db} / {plain} for the fixture's files, option named, value named, what is valid)
ERRORS = [
    ("show-no-db", ["show", "--study", STUDY], "--storage", "optuna.db", "no such file"),
    ("export-no-db", ["export", "--study", STUDY], "--storage", "optuna.db", "no such file"),
    (
        "missing-file",
        ["show", "--study", STUDY, "--storage", "sqlite:///missing.db"],
        "--storage",
        "sqlite:///missing.db",
        "no such file",
    ),
    (
        "not-a-url",
        ["show", "--study", STUDY, "--storage", "nonsense"],
        "--storage",
        "nonsense",
        "not a database URL",
    ),
    (
        "not-optuna",
        ["export", "--study", STUDY, "--storage", "sqlite:///{plain}"],
        "--storage",
        "plain.db",
        "not an Optuna storage",
    ),
    (
        "show-no-study",
        ["show", "--study", "nope", "--storage", "sqlite:///{db}"],
        "--study",
        "nope",
        f"studies: {STUDY}, empty, other-program",
    ),
    (
        "export-no-study",
        ["export", "--study", "nope", "--storage", "sqlite:///{db}"],
        "--study",
        "nope",
        f"studies: {STUDY}, empty, other-program",
    ),
    (
        "trial-too-big",
        ["export", "--study", STUDY, "--storage", "sqlite:///{db}", "--trial", "99"],
        "--trial",
        "99",
        "trials: 0-3",
    ),
    (
        "trial-negative",
        ["export", "--study", STUDY, "--storage", "sqlite:///{db}", "--trial", "-1"],
        "--trial",
        "-1",
        "trials: 0-3",
    ),
    (
        "trial-failed",
        ["export", "--study", STUDY, "--storage", "sqlite:///{db}", "--trial", "2"],
        "--trial",
        "2",
        "is FAIL, not COMPLETE; COMPLETE trials: 0-1",
    ),
    (
        "trial-running",
        ["export", "--study", STUDY, "--storage", "sqlite:///{db}", "--trial", "3"],
        "--trial",
        "3",
        "is RUNNING, not COMPLETE; COMPLETE trials: 0-1",
    ),
    (
        "out-onto-the-storage",
        ["export", "--study", STUDY, "--storage", "sqlite:///{db}", "--out", "{db}"],
        "--out",
        "optuna.db",
        "would overwrite",
    ),
    (
        "out-onto-the-storage-by-a-link",
        ["export", "--study", STUDY, "--storage", "sqlite:///{db}", "--out", "{link}"],
        "--out",
        "link.db",
        "the store of --storage",
    ),
    (
        "out-onto-the-storage-journal",
        ["export", "--study", STUDY, "--storage", "sqlite:///{db}", "--out", "{db}-wal"],
        "--out",
        "optuna.db-wal",
        "would overwrite",
    ),
    (
        "study-name-escapes-tuned",
        ["export", "--study", "../../escape", "--storage", "sqlite:///{db}"],
        "--study",
        "../../escape",
        "outside ./tuned",
    ),
    (
        "foreign-study",
        ["export", "--study", "other-program", "--storage", "sqlite:///{db}"],
        "--study",
        "other-program",
        "not made by pimpcs's tuning sweeper",
    ),
    (
        "no-complete-trial",
        ["export", "--study", "empty", "--storage", "sqlite:///{db}"],
        "--study",
        "empty",
        "no COMPLETE trial",
    ),
]


@pytest.mark.parametrize(
    ("argv", "option", "value", "valid"), [e[1:] for e in ERRORS], ids=[e[0] for e in ERRORS]
)
def test_failed_lookup_exits_2_and_creates_nothing(
    storage: Path, tmp_path: Path, argv: list[str], option: str, value: str, valid: str
) -> None:
    link = storage / "link.db"
    if not link.exists():
        link.symlink_to(storage / "optuna.db")
    argv = [a.format(db=storage / "optuna.db", plain=storage / "plain.db", link=link) for a in argv]
    studies, source = _tree(storage), _source_experiments()
    r = run_cli(argv, tmp_path, module="pimpcs.tune")
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr  # one line, no traceback
    assert f"error: {option} " in lines[0] and value in lines[0] and valid in lines[0], lines[0]
    assert not list(tmp_path.iterdir())  # no ./optuna.db, no ./tuned, nothing
    assert _tree(storage) == studies  # the storages (and plain.db's tables) untouched
    assert _source_experiments() == source
    assert not (SOURCE_EXPERIMENTS / f"tuned_{STUDY}.yaml").exists()


def test_show_prints_the_front(storage: Path, tmp_path: Path) -> None:
    shutil.copy(storage / "optuna.db", tmp_path / "optuna.db")  # the default: ./optuna.db
    r = run_cli(["show", "--study", STUDY], tmp_path, module="pimpcs.tune")
    assert r.returncode == 0, r.stderr
    assert [line.split()[0] for line in r.stdout.splitlines()] == ["0", "1"]


def test_export_defaults_outside_the_source_tree(storage: Path, tmp_path: Path) -> None:
    source = _source_experiments()
    argv = ["export", "--study", STUDY, "--storage", f"sqlite:///{storage / 'optuna.db'}"]
    r = run_cli(argv, tmp_path, module="pimpcs.tune")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "tuned" / "experiment" / f"tuned_{STUDY}.yaml"
    text = out.read_text()
    assert "# @package _global_" in text and "hidden: 8" in text  # best: success, then safe
    assert f"hydra.searchpath=[file://{tmp_path.resolve() / 'tuned'}]" in r.stdout
    assert _source_experiments() == source
    assert not (SOURCE_EXPERIMENTS / f"tuned_{STUDY}.yaml").exists()


def test_export_trial_to_out(storage: Path, tmp_path: Path) -> None:
    out = tmp_path / "x" / "t1.yaml"
    argv = ["export", "--study", STUDY, "--storage", f"sqlite:///{storage / 'optuna.db'}"]
    r = run_cli([*argv, "--trial", "1", "--out", str(out)], tmp_path, module="pimpcs.tune")
    assert r.returncode == 0, r.stderr
    assert "hidden: 12" in out.read_text()
