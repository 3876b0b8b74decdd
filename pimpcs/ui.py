"""``python -m pimpcs.ui``: the MLflow UI on the project's store, links to each experiment's
runs table (:mod:`pimpcs.experiments.ui`)."""

import sys

from pimpcs.experiments.ui import main

if __name__ == "__main__":
    sys.exit(main())
