"""``python -m pimpcs``: one tracked run (data -> P -> train -> evaluate)."""

from pimpcs.cli.main import main

if __name__ == "__main__":
    main()
