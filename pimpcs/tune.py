"""``python -m pimpcs.tune show|export``: look up and export tuning studies
(:mod:`pimpcs.cli.tune`)."""

import sys

if __name__ == "__main__":
    from pimpcs.util.heap import imports_kept

    with imports_kept():  # start-up's objects kept out of the collector's work
        from pimpcs.cli.tune import main
    sys.exit(main())
