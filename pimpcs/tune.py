"""``python -m pimpcs.tune show|export``: look up and export tuning studies
(:mod:`pimpcs.experiments.tuning.cli`)."""

import sys

from pimpcs.experiments.tuning.cli import main

if __name__ == "__main__":
    sys.exit(main())
