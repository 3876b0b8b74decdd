"""``python -m pimpcs.data export_dir=DIR``: generate (or load from the cache) and export the
expert data set D (:mod:`pimpcs.expert.data`)."""

if __name__ == "__main__":
    from pimpcs.util.heap import imports_kept

    with imports_kept():  # start-up's objects kept out of the collector's work
        from pimpcs.cli.commands import data_main
    data_main()
