"""``python -m pimpcs.report``: the ablation report from MLflow
(:mod:`pimpcs.experiments.report`)."""

import sys

from pimpcs.experiments.report_cli import main

if __name__ == "__main__":
    sys.exit(main())
