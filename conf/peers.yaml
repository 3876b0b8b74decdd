# python -m pimpcs.peers peer=do_mpc|do_mpc_on_d|do_mpc_like|neuromancer: a peer package's
# controller, trained with its own API on the configured plant, exported as a controller folder
# and measured on the scenario benchmark like pimpcs's runs (an MLflow run tagged peer=<name>;
# docs/peers.md).
# Needs the peers extra: pip install -c constraints.txt -e ".[peers]".
defaults:
  - config
  - _self_

# do_mpc (its sampler and MPC) | do_mpc_on_d (its Trainer on D) | do_mpc_like (its Trainer on D
# with pimpcs's network, target and step budget) | neuromancer (DPC)
peer: ???
out_dir: null   # the controller folder (controller.pt + system.json); null: <run dir>/controller

peers:
  # The box of states the peers sample: do-mpc's sampler draws its starts from it and scales the
  # network on it (it needs finite bounds on every state), the DPC draws its training starts from
  # it. null: the smallest box holding the system's start and OOD boxes, within its constraints.
  box_low: null
  box_high: null
  do_mpc:
    _target_: pimpcs.peers.dompc.DoMPCSettings
    n_samples: 50           # closed-loop starts of do-mpc's sampler (do_mpc only)
    trajectory_length: 60   # MPC steps per start: 50 x 60 = 3,000 solves (do_mpc only)
    n_hidden_layers: 3      # ApproxMPC's network (do-mpc's defaults: 3 x 50, tanh)
    n_neurons: 50
    act_fn: tanh
    epochs: 200             # Trainer n_epochs
    batch_size: 1000        # Trainer's defaults from here on
    learning_rate: 1.0e-3
    val: 0.2
    scheduler: true
  neuromancer:
    _target_: pimpcs.peers.dpc.DPCSettings
    n_samples: 500          # training starts drawn from the box
    n_dev: 100              # dev starts: early stopping, the best model kept
    nsteps: 40              # rollout periods (2 s at 20 Hz): 500 starts x 40 x 20 epochs
    hsizes: [32, 32]        # MLP_bounds hidden layers
    activation: relu
    epochs: 20
    batch_size: 100
    lr: 1.0e-3
    patience: 20
    warmup: 10
    constraint_weight: 100.0  # penalty on the tightened state constraints
    cost_scale: 0.1           # the expert's cost x this, as the objective
