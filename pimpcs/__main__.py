"""``python -m pimpcs``: one tracked run (data -> P -> train -> evaluate)."""

if __name__ == "__main__":
    from pimpcs.util.heap import imports_kept

    with imports_kept():  # start-up's objects kept out of the collector's work
        from pimpcs.cli.main import main
    main()
