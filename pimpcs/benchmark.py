"""``python -m pimpcs.benchmark controller_dir=DIR``: the scenario benchmark of an exported
controller (:mod:`pimpcs.evaluation.benchmark`)."""

if __name__ == "__main__":
    from pimpcs.util.heap import imports_kept

    with imports_kept():  # start-up's objects kept out of the collector's work
        from pimpcs.cli.commands import benchmark_main
    benchmark_main()
