"""``python -m pimpcs.peers peer=do_mpc|do_mpc_on_d|neuromancer`` (:mod:`pimpcs.peers.app`)."""

from pimpcs.peers.app import main

if __name__ == "__main__":
    main()
