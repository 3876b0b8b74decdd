"""Regenerate docs/results.md from the stored runs (pimpcs.analysis.pages).

    python scripts/results_pages.py [--tracking-uri URI] [--source EXPERIMENT[:SWEEP_ID]]...
                                    [--out docs/results.md] [--reports reports/results]

Each ``--source`` is one section: the experiment's latest sweep (or the one named), read back
from the store with its command, date, seeds, episodes and every setting that differs from the
current defaults. Default source: ``ablation``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(prog="python scripts/results_pages.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--tracking-uri", default=None, help="default: sqlite:///./mlflow.db")
    ap.add_argument("--source", action="append", default=None, metavar="EXPERIMENT[:SWEEP][@TAG]")
    ap.add_argument("--out", default="docs/results.md")
    ap.add_argument("--reports", default="reports/results")
    a = ap.parse_args(argv)
    from pimpcs.analysis.pages import Source, write_page
    from pimpcs.tracking.store import resolve_uri

    uri = resolve_uri(a.tracking_uri)
    from pimpcs.tracking.store import sqlite_file
    from pimpcs.util.outputs import Output, OutputClash, check_outputs, sqlite_store

    db = sqlite_file(uri)
    try:  # never into the store it reads (its file, journals, mlartifacts/)
        check_outputs(
            [Output("--out", a.out, Path(a.out)), Output("--reports", a.reports, Path(a.reports),
                                                         "dir", ("*",))],
            [sqlite_store("--tracking-uri", a.tracking_uri or uri, db, mlflow=True)] if db else [],
        )  # fmt: skip
    except OutputClash as e:
        print(f"results_pages: {e}", file=sys.stderr)
        return 2
    sources = [Source.parse(s) for s in (a.source or ["ablation"])]
    try:
        text = write_page(sources, uri, Path(a.out), Path(a.reports), argv)
    except ValueError as e:  # a source that names no usable sweep: the page is left as it was
        print(f"results_pages: {e}", file=sys.stderr)
        return 2
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
