"""The peers: other packages' MPC surrogates trained with their own APIs on pimpcs's plant and
measured by pimpcs's benchmark (``python -m pimpcs.peers peer=<name>``, docs/peers.md).

- ``do_mpc``: do-mpc's approximate MPC end to end (its MPC, ``AMPCSampler``, ``Trainer``,
  ``ApproxMPC``), :mod:`pimpcs.peers.dompc`;
- ``do_mpc_on_d``: do-mpc's ``Trainer`` and ``ApproxMPC`` on pimpcs's data set D;
- ``do_mpc_like``: like for like with pimpcs's No. 1: do-mpc's ``Trainer``
  on D with pimpcs's network (3 x 10 sigmoid, 312 parameters), the correction ``u_c`` as its
  output and the run's own step budget (``train.epochs`` x batches of ``train.batch_size``);
- ``neuromancer``: NeuroMANCER's differentiable predictive control, :mod:`pimpcs.peers.dpc`.

Each peer's controller is exported as a controller folder (``controller.pt`` + ``system.json``)
on pimpcs's control law ``u = sat(u_e + K s + u_c)``: the peers command the total input ``u``,
so the exported module returns ``u_c = u_peer(s) - u_e - K s`` and the plant applies
``sat(u_peer(s))``, which is the peer's own command (:mod:`pimpcs.peers.common`). The peers are
an optional extra (``pip install -e ".[peers]"``); nothing else in pimpcs imports them.
"""

PEERS = ("do_mpc", "do_mpc_on_d", "do_mpc_like", "neuromancer")
# the Python package each peer needs (what the command checks before anything is written)
PACKAGES = {"do_mpc": "do_mpc", "do_mpc_on_d": "do_mpc", "do_mpc_like": "do_mpc",
            "neuromancer": "neuromancer"}  # fmt: skip
