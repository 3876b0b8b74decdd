# pimpcs main config: data -> P -> train -> evaluate, tracked in MLflow.
# Default controller: the paper's No. 7 (L1, L2, L3~ with the auxiliary set).
defaults:
  - expert: nmpc
  - data: plain          # how D grows: plain | dagger | dart (conf/data)
  # train before controller: a controller may set training keys (the control No. 1t does)
  - train: default
  - controller: no7      # the Table I row: selects loss_set and aux (conf/controller)
  - model: mlp
  - eval: default
  - safety: none         # none | filter: runtime safety filter with MPC fallback (conf/safety)
  - tracking: mlflow
  # the plant (conf/dynamics); its file also selects the system's scenario suite
  # (conf/scenario/<system>/) and the start states of D (conf/start_states)
  - dynamics: planar_quadrotor
  - _self_
  # the forms of L2-L4 (conf/loss_forms): acting (default) | paper; after _self_ because each
  # sets lyapunov.decrease, the margin of both the fit of P and L3
  - loss_forms: acting

# What the surrogate's input holds: state (the measured state) | disturbance (the state and the
# offset-free expert's disturbance estimate, with expert=offset_free; D's disturbances drawn
# from |d_i| <= disturbance_bound_i, one per velocity state): conf/experiment/offset_free_surrogate.yaml
learner:
  inputs: state
  disturbance_bound: null

seed: 0
n_jobs: 2                 # parallel expert rollouts (loky processes, or Ray tasks at once)
backend: loky             # loky (this machine) | ray: rollouts and labels as Ray tasks
ray_address: auto         # backend=ray: auto (this machine's cluster or $RAY_ADDRESS) | host:port
cache_dir: .cache/pimpcs  # relative paths are taken from the launch directory
run_name: null
ensemble_seeds: null      # e.g. [0,1,2]: these seeds trained as one stacked ensemble, one MLflow run each
ensemble_controllers: null  # e.g. [no1,no2]: these controllers (x ensemble_seeds) in that ensemble

# Statistical certificate: exact (Clopper-Pearson) lower bounds on each scenario's success and
# safe probabilities from its test episodes, holding with confidence 1 - delta.
cert:
  delta: 0.05
  target: 0.95       # the bound the printed episode counts are sized for

# Closed-loop simulation: 15 s = 300 periods of dt_c, RK4 substeps of the true ODE per period.
sim:
  _target_: pimpcs.simulation.simulate.SimSettings
  steps: 300
  substeps: 10

# Weights of w1 L1 + w2 L2 + w3 L3 + w4 L4; a term is used only if the loss set names it.
# Declared (defaults, ranges) by pimpcs.learn.losses.Weights; these values are its defaults.
weights:
  w1: 1.0
  w2: 1000.0
  w3: 1.0
  w4: 100.0

lyapunov:
  _target_: pimpcs.learn.lyapunov.LyapunovSettings
  trace: null         # normalisation trace(P) (null: n, the number of states): rules out P -> 0
  eps: 1.0e-3         # P >= eps I
  # decrease (require V(s+) <= (1 - decrease) V(s)) is set by loss_forms alone (conf/loss_forms:
  # acting 0.05, paper 0), the margin of both the fit of P and L3
  solver: CLARABEL

# A proof of the learned closed loop after training (pimpcs.verification, docs/verification.md):
# the largest level c with V(F(s)) <= (1 - alpha) V(s) on c_in <= V <= c, logged as verify/*
verify:
  _target_: pimpcs.verification.settings.VerifySettings
  enabled: false     # true: prove after training (minutes; python -m pimpcs.verify does it later)
  P: both            # run (the run's P) | fit (fitted to the learned loop) | both
  alpha: 1.0e-3
  time_limit: 300.0  # seconds for all proofs of the run
  max_boxes: 2000000
  float32: true      # cover torch's float32 evaluation of the network

# Hydra's own settings checked before Hydra acts on them (output folders, launcher n_jobs)
hydra:
  callbacks:
    pimpcs_start_checks:
      _target_: pimpcs.plugins.start_checks.StartChecks
