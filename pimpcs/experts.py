"""``python -m pimpcs.experts``: MPC experts side by side on the scenario suite
(:mod:`pimpcs.experiments.experts`)."""

from pimpcs.experiments.experts import main

if __name__ == "__main__":
    main()
