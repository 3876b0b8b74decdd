"""The report's command line: ``python -m pimpcs.report`` (see :mod:`pimpcs.analysis.report`).

Every argument is checked before MLflow opens anything; a bad one is one line on stderr and
exit 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pimpcs.analysis.report import REPORT_FILES, build_report
from pimpcs.analysis.sweep_records import load_runs
from pimpcs.config import ConfigError, writable_dir
from pimpcs.tracking.store import ForeignStore, check_store, resolve_uri, sqlite_file
from pimpcs.util.interrupts import command
from pimpcs.util.outputs import Output, OutputClash, check_outputs, sqlite_store


class _BadArgument(ValueError):
    """A bad command-line argument: ``main`` prints it as one line and exits 2."""


def _check_arguments(a: argparse.Namespace, uri: str) -> None:
    """Before MLflow opens anything: the store exists and is MLflow's (a report reads, so it
    never creates one, nor adds MLflow's tables to another program's database), ``--out`` is
    a directory that can be made."""
    try:
        check_store(uri, "--tracking-uri", must_exist=True, value=a.tracking_uri or uri)
    except ForeignStore as e:
        raise _BadArgument(str(e)) from None
    try:  # the main run's check of a folder that can be made, under the flag's name
        out = writable_dir("--out", a.out)
    except ConfigError as e:
        raise _BadArgument(str(e)) from None
    db = sqlite_file(uri)
    try:  # never into the store it reads (its file, journals, mlartifacts/)
        check_outputs(
            [Output("--out", a.out, out, "dir", REPORT_FILES)],
            [sqlite_store("--tracking-uri", a.tracking_uri or uri, db, mlflow=True)] if db else [],
        )
    except OutputClash as e:
        raise _BadArgument(str(e)) from None


def main(argv: list[str] | None = None) -> int:

    ap = argparse.ArgumentParser(
        prog="python -m pimpcs.report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--tracking-uri", default=None, help="default: sqlite:///./mlflow.db")
    ap.add_argument("--experiment", default="ablation")
    ap.add_argument("--sweep-id", default=None)
    ap.add_argument("--out", default="reports/ablation")
    ap.add_argument("--no-log", action="store_true", help="do not log to the parent run")
    ap.add_argument(
        "--by", default=None, metavar="TAG", help="one Table I per value of this run tag (cell)"
    )
    a = ap.parse_args(argv)
    return command(ap.prog, lambda: _run(ap, a))


def _run(ap: argparse.ArgumentParser, a: argparse.Namespace) -> int:
    uri = resolve_uri(a.tracking_uri)
    try:
        _check_arguments(a, uri)
        rep = build_report(uri, a.experiment, a.sweep_id, Path(a.out), a.by, strict_by=True)
        if not a.no_log:
            # mlflow is imported where used: a command's config check and --help run without it
            # (docs/development.md, Imports)
            import mlflow

            _, sweep_id, parent = load_runs(uri, a.experiment, a.sweep_id)
            if parent:
                client = mlflow.MlflowClient(uri)
                for f in rep.files:
                    client.log_artifact(parent, str(f), "report")
    except _BadArgument as e:
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # load_runs: no such experiment, sweep or runs
        if not isinstance(e.code, str):
            raise
        print(
            f"{ap.prog}: error: {e.code.removeprefix('pimpcs.analysis.report: ')}",
            file=sys.stderr,
        )
        return 2
    print(rep.markdown)
    print(f"written: {', '.join(str(f) for f in rep.files)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from pimpcs.util.heap import skip_final_collection

    skip_final_collection()
    sys.exit(main())
