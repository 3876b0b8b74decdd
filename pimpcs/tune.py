"""``python -m pimpcs.tune show|export``: look up and export tuning studies
(:mod:`pimpcs.cli.tune`)."""

import sys

from pimpcs.cli.tune import main

if __name__ == "__main__":
    sys.exit(main())
