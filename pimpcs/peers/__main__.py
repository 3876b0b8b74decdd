"""``python -m pimpcs.peers peer=do_mpc|do_mpc_on_d|neuromancer`` (:mod:`pimpcs.peers.app`)."""

if __name__ == "__main__":
    from pimpcs.util.heap import imports_kept

    with imports_kept():  # start-up's objects kept out of the collector's work
        from pimpcs.peers.app import main
    main()
