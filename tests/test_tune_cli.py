"""``python -m pimpcs.tune show/export`` look-ups through the real command line, and studies
tuned on the formal metric (the run's verify stage; at the end of the file).

A failed look-up must exit 2 with one line naming the option, the value and what is valid, and
create nothing: no ``./optuna.db`` (opening a missing SQLite file creates it), no tables in a
database that is not Optuna's, no file in the source tree. The study is a real SQLite file with
a few told trials; no training is needed.
"""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path
from types import SimpleNamespace

import optuna
import pytest

from pimpcs.plugins.tuning.trials import objective_error, returned_metrics
from tests.cli import TINY_SPACE, TINY_TUNE, mlflow_runs, run_cli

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
    storage, tmp_path, argv, option, value, valid, monkeypatch, capsys
) -> None:
    """The command's entry point in this process (tests/refusals.py; the next test runs one
    case through a fresh interpreter)."""
    from pimpcs.cli.tune import main
    from tests.refusals import run_argparse

    argv = _lookup_argv(storage, argv)
    studies, source = _tree(storage), _source_experiments()
    code, err = run_argparse(main, argv, tmp_path, monkeypatch, capsys)
    _assert_refused(code, err, option, value, valid)
    assert not list(tmp_path.iterdir())  # no ./optuna.db, no ./tuned, nothing
    assert _tree(storage) == studies  # the storages (and plain.db's tables) untouched
    assert _source_experiments() == source
    assert not (SOURCE_EXPERIMENTS / f"tuned_{STUDY}.yaml").exists()


def test_failed_lookup_through_the_command_line(storage: Path, tmp_path: Path) -> None:
    _, argv, option, value, valid = next(e for e in ERRORS if e[0] == "not-optuna")
    studies = _tree(storage)
    r = run_cli(_lookup_argv(storage, argv), tmp_path, module="pimpcs.tune")
    _assert_refused(r.returncode, r.stderr, option, value, valid)
    assert not list(tmp_path.iterdir()) and _tree(storage) == studies


def _lookup_argv(storage: Path, argv: list[str]) -> list[str]:
    link = storage / "link.db"
    if not link.exists():
        link.symlink_to(storage / "optuna.db")
    return [a.format(db=storage / "optuna.db", plain=storage / "plain.db", link=link) for a in argv]


def _assert_refused(code, err: str, option: str, value: str, valid: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # one line, no traceback
    assert f"error: {option} " in lines[0] and value in lines[0] and valid in lines[0], lines[0]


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


# ---- tuning on the formal metric: hydra.sweeper.objectives naming verify/fraction_of_D on tiny
# settings (an ensemble job, whose members each prove their own controller, and one job per
# seed), the refusals of objectives no job can return, the error's parts on hand-made results
FORMAL = "hydra.sweeper.objectives=[val/success_rate,verify/fraction_of_D]"
# the proof stage cut to 5 s (its result only has to be told, not large), and the
# search space's activations those the proof encloses (elu is refused)
VERIFY = ["verify.enabled=true", "verify.time_limit=5", "verify.P=fit",
          "hydra.sweeper.search_space.activation.choices=[sigmoid,tanh]"]  # fmt: skip


def _study(tmp_path, name: str, *extra: str) -> list[str]:
    return [
        "+sweep=tune", "-m", *TINY_TUNE, *TINY_SPACE, f"hydra.sweeper.study_name={name}",
        "hydra.sweeper.n_trials=1", "hydra.sweeper.n_parallel=1", *extra,
    ]  # fmt: skip


def _seed_runs(db, trial_number: int):
    _, runs = mlflow_runs(db, "tune")
    trial = next(r for r in runs if r.data.tags.get("role") == "trial"
                 and r.data.tags["optuna_trial"] == str(trial_number))  # fmt: skip
    seeds = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == trial.info.run_id]
    return trial, sorted(seeds, key=lambda r: r.data.tags["seed"])


def _tuned_on_the_proved_share(tmp_path, tiny_cache, name: str, seeds: list[int], *extra):
    """A one-trial study on val/success_rate and verify/fraction_of_D: the trial COMPLETE,
    each seed's run with its own proof's metrics, the trial told (and its MLflow run given)
    the mean over its seeds of what the seeds' runs logged."""
    seeds_arg = f"hydra.sweeper.seeds=[{','.join(map(str, seeds))}]"
    r = run_cli([*_study(tmp_path, name, FORMAL, *VERIFY, seeds_arg, *extra), tiny_cache], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    study = optuna.load_study(study_name=name, storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    (t,) = study.trials
    assert t.state.name == "COMPLETE"
    trial, runs = _seed_runs(tmp_path / "mlflow.db", t.number)
    assert [x.data.tags["seed"] for x in runs] == [str(s) for s in seeds]
    for x in runs:  # each seed's run proved its own controller
        m = x.data.metrics
        assert {"verify/level", "verify/proved", "verify/fraction_of_D"} <= set(m)
        assert 0 <= m["verify/fraction_of_D"] <= 1
    for i, k in enumerate(("val/success_rate", "verify/fraction_of_D")):
        want = sum(x.data.metrics[k] for x in runs) / len(runs)
        assert t.values[i] == pytest.approx(want) and trial.data.metrics[k] == pytest.approx(want)
        for x in runs:
            got = trial.data.metrics[f"seed{x.data.tags['seed']}_{k}"]
            assert got == pytest.approx(x.data.metrics[k])


@pytest.mark.slow
def test_an_ensemble_study_tunes_on_each_members_proof(tmp_path, tiny_cache):
    """The default: one job trains seeds 0 and 1 together; each member proves its own
    controller and returns ``seed<s>/verify/*``."""
    _tuned_on_the_proved_share(tmp_path, tiny_cache, "ens", [0, 1])


@pytest.mark.slow
def test_a_study_of_one_job_per_seed_tunes_on_its_proof(tmp_path, tiny_cache):
    """``hydra.sweeper.ensemble=false``: the job's run returns its ``verify/*``."""
    _tuned_on_the_proved_share(
        tmp_path, tiny_cache, "per-seed", [0], "hydra.sweeper.ensemble=false"
    )


def test_a_study_whose_proof_stage_cannot_run_is_refused(tmp_path, monkeypatch, capsys):
    """Exit 2 before any study or run exists, naming the option, the value and what works:
    verify/* objectives with ``verify.enabled=false`` (the default); the stage on with the
    default search space, whose ``elu`` the proof does not enclose."""
    cases = [
        ([FORMAL], "hydra.sweeper.objectives=[val/success_rate,verify/fraction_of_D]",
         ["verify.enabled=false", "add verify.enabled=true"]),
        ([FORMAL, "verify.enabled=true"],
         "hydra.sweeper.search_space.activation.choices=[sigmoid,tanh,elu] is invalid",
         ["not elu", "e.g. hydra.sweeper.search_space.activation.choices=[sigmoid,tanh]"]),
    ]  # fmt: skip
    from pimpcs.cli.main import main
    from tests.refusals import run_hydra

    for extra, option, parts in cases:  # the entry point in this process (sys.argv set)
        code, err = run_hydra(main, "pimpcs", _study(tmp_path, "off", *extra), tmp_path,
                              monkeypatch, capsys)  # fmt: skip
        assert code == 2, err[-2000:]
        assert option in err and all(p in err for p in parts), err[-2000:]
        assert "Traceback" not in err
        assert not (tmp_path / "optuna.db").exists() and not (tmp_path / "mlflow.db").exists()


def test_a_run_proving_an_activation_the_proof_does_not_enclose_is_refused(
    tmp_path, monkeypatch, capsys
):
    """``verify.enabled=true model.activation=elu``: exit 2 at the start, not after training."""
    from pimpcs.cli.main import main
    from tests.cli import TINY
    from tests.refusals import run_hydra

    args = [*TINY, "verify.enabled=true", "model.activation=elu"]
    code, err = run_hydra(main, "pimpcs", args, tmp_path, monkeypatch, capsys)
    assert code == 2 and "model.activation=elu" in err and "sigmoid, tanh" in err, err[-2000:]
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / ".cache").exists()


def _job(value) -> SimpleNamespace:
    return SimpleNamespace(return_value=value)


class _Failed:
    @property
    def return_value(self):
        raise RuntimeError("the job raised")


def test_the_metrics_each_seed_returned_by_hand():
    ens = _job({"seed0/a": 1.0, "seed0/verify/level": 0.5, "seed2/a": 3.0})
    assert returned_metrics([ens], [0, 1, 2], True) == [
        {"a": 1.0, "verify/level": 0.5}, None, {"a": 3.0}
    ]  # fmt: skip
    assert returned_metrics([_Failed()], [0, 1], True) == [None, None]
    per_seed = [_job({"a": 1.0}), _Failed(), _job(None), _job({})]
    assert returned_metrics(per_seed, [0, 1, 2, 3], False) == [{"a": 1.0}, None, None, None]


def test_an_objective_no_finished_job_returned_is_named_with_what_they_did():
    returned = [{"val/success_rate": 1.0, "val/safe_rate": 1.0, "success_rate": 0.5,
                 "data/n_aux": 100.0}, None]  # fmt: skip
    assert objective_error(["val/success_rate", "val/safe_rate"], returned, 3) is None
    assert objective_error(["val/success_rate"], [None, None], 3) is None  # failed: not told why
    why = objective_error(["val/success_rate", "verify/fraction_of_D"], returned, 3)
    assert why.startswith(
        "hydra.sweeper.objectives=[val/success_rate,verify/fraction_of_D] is invalid"
    )
    assert "trial 3 returned no verify/fraction_of_D" in why and "verify.enabled=true" in why
    assert "4 metrics: " in why and "at the top level success_rate" in why
    assert "the groups data/*, val/*" in why
    typo = objective_error(["val/sucess_rate"], returned, 0)
    assert "returned no val/sucess_rate;" in typo and "the closest val/success_rate" in typo
    assert "verify.enabled" not in typo
