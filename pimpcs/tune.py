"""``python -m pimpcs.tune show|export``: look up and export tuning studies
(:mod:`pimpcs.experiments.tune`)."""

import sys

from pimpcs.experiments.tune import main

if __name__ == "__main__":
    sys.exit(main())
