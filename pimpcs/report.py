"""``python -m pimpcs.report``: the ablation report from MLflow
(:mod:`pimpcs.analysis.report`)."""

import sys

if __name__ == "__main__":
    from pimpcs.util.heap import imports_kept

    with imports_kept():  # start-up's objects kept out of the collector's work
        from pimpcs.cli.report import main
    sys.exit(main())
