"""``python -m pimpcs.benchmark controller_dir=DIR``: the scenario benchmark of an exported
controller (:mod:`pimpcs.evaluation.benchmark`)."""

from pimpcs.cli.commands import benchmark_main

if __name__ == "__main__":
    benchmark_main()
