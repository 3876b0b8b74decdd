"""``python -m pimpcs.ui``: the MLflow UI on the project's store, links to each experiment's
runs table (:mod:`pimpcs.cli.ui`)."""

import sys

if __name__ == "__main__":
    from pimpcs.util.heap import imports_kept

    with imports_kept():  # start-up's objects kept out of the collector's work
        from pimpcs.cli.ui import main
    sys.exit(main())
