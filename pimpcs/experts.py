"""``python -m pimpcs.experts``: MPC experts side by side on the scenario suite
(:mod:`pimpcs.cli.experts`)."""

from pimpcs.cli.experts import main

if __name__ == "__main__":
    main()
