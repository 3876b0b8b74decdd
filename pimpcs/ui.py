"""``python -m pimpcs.ui``: the MLflow UI on the project's store, links to each experiment's
runs table (:mod:`pimpcs.cli.ui`)."""

import sys

from pimpcs.cli.ui import main

if __name__ == "__main__":
    sys.exit(main())
