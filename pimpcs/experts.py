"""``python -m pimpcs.experts``: MPC experts side by side on the scenario suite
(:mod:`pimpcs.cli.experts`)."""

if __name__ == "__main__":
    from pimpcs.util.heap import imports_kept

    with imports_kept():  # start-up's objects kept out of the collector's work
        from pimpcs.cli.experts import main
    main()
