"""``python -m pimpcs.data export_dir=DIR``: generate (or load from the cache) and export the
expert data set D (:mod:`pimpcs.expert.data`)."""

from pimpcs.cli.commands import data_main

if __name__ == "__main__":
    data_main()
