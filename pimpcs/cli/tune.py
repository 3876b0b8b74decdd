"""``python -m pimpcs.tune show|export``: look up a study and export a trial.

``show --study NAME`` prints the Pareto front; ``export --study NAME [--trial N] [--out FILE]``
writes a trial as an experiment config (default ``./tuned/experiment/tuned_<study>.yaml``) that
``python -m pimpcs +experiment=tuned_<study> hydra.searchpath=[file://$PWD/tuned]`` runs
directly. Neither ever creates a storage: a missing file, study or trial exits 2 naming the
option, the value and what exists.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from omegaconf import OmegaConf

from pimpcs.config import CONF
from pimpcs.plugins.tuning.results import front_trials
from pimpcs.plugins.tuning.storage import (
    OPTUNA_TABLES,
    default_storage,
    rdb_storage,
    sqlite_path,
)
from pimpcs.tracking.store import store_tables
from pimpcs.util.interrupts import command
from pimpcs.util.outputs import Output, OutputClash, atomic_write, check_outputs, sqlite_store

if TYPE_CHECKING:
    import optuna


class LookupFailed(ValueError):
    """A failed look-up of the tuning CLI: names the option, the value given and what is valid.

    ``main`` prints it as one line and exits 2 (argparse's code for a bad argument).
    """

    def __init__(self, option: str, value: object, why: str) -> None:
        super().__init__(f"{option} {value}: {why}".replace("\n", " "))


def _ranges(numbers: Iterable[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``'0-2, 5'``: trial numbers, short."""
    ns, out, i = sorted(set(numbers)), [], 0
    while i < len(ns):
        j = i
        while j + 1 < len(ns) and ns[j + 1] == ns[j] + 1:
            j += 1
        out.append(str(ns[i]) if i == j else f"{ns[i]}-{ns[j]}")
        i = j + 1
    return ", ".join(out) or "none"


def open_existing_storage(url: str) -> optuna.storages.RDBStorage:
    """Open a storage that must already hold Optuna's tables; never create one.

    For SQLite the file is checked first (exists, is an SQLite database with Optuna's tables,
    read only), since opening a missing file would create it and opening another database
    (MLflow's, say) would add Optuna's tables to it.
    """
    # optuna and sqlalchemy are imported where used: a command's config check and --help run without
    # them (docs/development.md, Imports)
    from sqlalchemy.exc import ArgumentError

    try:
        path = sqlite_path(url)
    except ArgumentError:
        raise LookupFailed(
            "--storage", url, "not a database URL (e.g. sqlite:///optuna.db)"
        ) from None
    if path is not None:
        if not path.is_file():
            raise LookupFailed(
                "--storage",
                url,
                f"no such file {path.resolve()} (the default is ./optuna.db in the current "
                "directory: run from where the study was started or pass --storage)",
            )
        try:
            tables = store_tables(path)  # read only: the file is left as it was
        except sqlite3.Error as e:
            raise LookupFailed("--storage", url, f"not an SQLite database ({e})") from None
        if not OPTUNA_TABLES.issubset(tables):
            raise LookupFailed("--storage", url, "not an Optuna storage (no Optuna tables)")
    try:
        return rdb_storage(url, create_tables=False)
    except Exception as e:  # driver, server or schema-version errors, one line
        raise LookupFailed("--storage", url, f"cannot open: {e}") from None


def load_existing_study(url: str, study_name: str) -> optuna.Study:
    """The study, or a LookupFailed listing the studies that exist."""
    import optuna

    storage = open_existing_storage(url)
    names = optuna.get_all_study_names(storage)
    if study_name not in names:
        where = f"no such study in {url}"
        raise LookupFailed(
            "--study", study_name, f"{where}; studies: {', '.join(sorted(names)) or 'none'}"
        )
    return optuna.load_study(study_name=study_name, storage=storage)


def pick_trial(study: optuna.Study, trial: int | None) -> optuna.trial.FrozenTrial:
    """Trial ``trial`` (COMPLETE), or the best Pareto trial (lexicographic: success, then safe)."""
    import optuna

    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    complete = [n for n, t in trials.items() if t.state == optuna.trial.TrialState.COMPLETE]
    name = study.study_name
    if trial is None:
        front = front_trials(study)
        if not front:
            raise LookupFailed(
                "--study", name, f"has no COMPLETE trial to export ({len(trials)} trials)"
            )
        return max(front, key=lambda t: tuple(t.values))
    if trial not in trials:
        raise LookupFailed(
            "--trial", trial, f"no such trial in study {name}; trials: {_ranges(trials)}"
        )
    t = trials[trial]
    if t.state != optuna.trial.TrialState.COMPLETE:
        raise LookupFailed(
            "--trial",
            trial,
            f"trial {trial} of study {name} is {t.state.name}, not COMPLETE; "
            f"COMPLETE trials: {_ranges(complete)}",
        )
    return t


def export_trial(
    storage: str, study_name: str, trial: int | None, out: Path, base: str | None = None
) -> Path:
    """Write a trial's parameters as a Hydra experiment config (``# @package _global_``).

    Raises LookupFailed (nothing written) for a missing storage, study or trial.
    """
    study = load_existing_study(storage, study_name)
    t = pick_trial(study, trial)
    if "mlflow_run_id" not in t.user_attrs:  # every pimpcs trial records its MLflow run
        raise LookupFailed(
            "--study",
            study_name,
            f"was not made by pimpcs's tuning sweeper (trial {t.number} records no "
            f"mlflow_run_id); its parameters {sorted(t.params)} are not known to be pimpcs "
            f"settings, so it is not exported as a pimpcs experiment",
        )
    nested: dict[str, Any] = {}
    for k, v in t.params.items():
        node = nested
        *parents, leaf = k.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    header = (
        f"# @package _global_\n# Trial {t.number} of Optuna study {study_name} "
        f"({storage}); values {t.values}\n"
    )
    if base:
        header += f"defaults:\n  - override /controller: {base}\n"
    return atomic_write(out, header + OmegaConf.to_yaml(OmegaConf.create(nested)))


def default_export(study_name: str, base: str | Path | None = None) -> Path:
    """``./tuned/experiment/tuned_<study>.yaml``: in the current directory, beside ``optuna.db``
    and ``mlflow.db``, never in the source tree (an installed package's may be read-only, and a
    checkout's would get a file that git sees); the ``experiment/`` level makes ``./tuned`` a
    Hydra search path: ``+experiment=tuned_<study> hydra.searchpath=[file://$PWD/tuned]``."""
    return Path(base or Path.cwd()) / "tuned" / "experiment" / f"tuned_{study_name}.yaml"


def _run_hint(path: Path) -> str:
    """How to run an exported config: the search path its ``experiment/`` folder needs."""
    path = path.resolve()
    conf = CONF
    cmd = f"python -m pimpcs +experiment={path.stem}"
    if path.parent == conf / "experiment":
        return f"run it with: {cmd}"
    if path.parent.name == "experiment":
        return f"run it with: {cmd} 'hydra.searchpath=[file://{path.parent.parent}]'"
    return f"to run it, put it in a folder experiment/ of a Hydra search path and use {cmd}"


def check_study_name(name: str, given_out: bool) -> None:
    """A study name that makes a file name: the default ``--out`` is
    ``./tuned/experiment/tuned_<study>.yaml``, which a name with ``/`` or ``..`` would move
    outside ``./tuned``."""
    if not given_out and ("/" in name or "\\" in name or ".." in name or "\0" in name):
        raise LookupFailed(
            "--study",
            name,
            "cannot name the default output tuned/experiment/tuned_<study>.yaml (it holds "
            "'/', '\\' or '..', so the file would land outside ./tuned); give --out FILE",
        )


def check_export_args(
    out: Path, base: str | None, given: bool = True, storage: str | None = None
) -> None:
    """``--out`` a file that can be written (not a directory, its folder creatable), never the
    study's own storage (or its companions), and ``--base`` a controller config that exists,
    or the written file could not be composed."""
    db = sqlite_path(storage) if storage else None
    if db is not None:
        try:
            check_outputs(
                [Output("--out", str(out), out)], [sqlite_store("--storage", storage, db)]
            )
        except OutputClash as e:
            raise LookupFailed("--out", str(out), str(e).split(" is invalid: ", 1)[1]) from None
    conf = CONF / "controller"
    valid = sorted(p.stem for p in conf.glob("*.yaml"))
    if base and base not in valid:
        raise LookupFailed("--base", base, f"no such controller config; valid: {', '.join(valid)}")
    shown = str(out) if given else f"(default) {out}"
    if out.is_dir():
        raise LookupFailed("--out", shown, "is a directory; give a file path (e.g. tuned.yaml)")
    p = out.parent
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise LookupFailed("--out", shown, f"{p} is not a directory")
    try:
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as e:
        raise LookupFailed("--out", shown, f"cannot create files in {p} ({e.strerror})") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pimpcs.tune")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="write a trial as an experiment config")
    ex.add_argument("--study", required=True)
    ex.add_argument("--storage", default=None, help="default: sqlite:///./optuna.db")
    ex.add_argument("--trial", type=int, default=None, help="default: best Pareto trial")
    ex.add_argument("--base", default="no6", help="controller config the trial tuned")
    ex.add_argument(
        "--out",
        default=None,
        help="default: ./tuned/experiment/tuned_<study>.yaml (run it with "
        "+experiment=tuned_<study> hydra.searchpath=[file://$PWD/tuned])",
    )
    sh = sub.add_parser("show", help="print the Pareto front of a study")
    sh.add_argument("--study", required=True)
    sh.add_argument("--storage", default=None, help="default: sqlite:///./optuna.db")
    a = ap.parse_args(argv)
    return command(f"{ap.prog} {a.cmd}", lambda: _run(ap, a))


def _run(ap: argparse.ArgumentParser, a: argparse.Namespace) -> int:
    storage = a.storage or default_storage()
    try:
        if a.cmd == "export":
            check_study_name(a.study, a.out is not None)
            out = Path(a.out) if a.out else default_export(a.study)
            check_export_args(out, a.base, a.out is not None, storage)  # before any look-up
            path = export_trial(storage, a.study, a.trial, out, a.base)
            print(f"wrote {path}; {_run_hint(path)}")
        else:
            study = load_existing_study(storage, a.study)
            front = front_trials(study)
            if not front:
                print(f"study {a.study}: no COMPLETE trial yet ({len(study.trials)} trials)")
            for t in front:
                print(t.number, t.values, json.dumps(t.params))
    except LookupFailed as e:
        print(f"{ap.prog} {a.cmd}: error: {e}", file=sys.stderr)
        return 2
    return 0
