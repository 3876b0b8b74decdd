"""``python -m pimpcs``: one tracked run (data -> P -> train -> evaluate)."""

from pimpcs.experiments.app import main

if __name__ == "__main__":
    main()
