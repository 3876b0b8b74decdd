"""``python -m pimpcs.report``: the ablation report from MLflow
(:mod:`pimpcs.analysis.report`)."""

import sys

from pimpcs.cli.report import main

if __name__ == "__main__":
    sys.exit(main())
