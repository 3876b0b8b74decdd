# @package _global_
# Tune loss weights and architecture of the full PI-MPCS loss (No. 6: L1, L2, L3~, L4~ with the
# auxiliary set) for success and safe rate, each trial the mean over 3 seeds (one job per trial,
# its seeds as one stacked ensemble; hydra.sweeper.ensemble=false: one job per seed).
#   python -m pimpcs +sweep=tune -m [hydra.sweeper.n_trials=60] [hydra.sweeper.study_name=NAME]
#   narrow or widen a range: hydra.sweeper.search_space.w4.high=1e5
#   on the proved share of D too (the verify stage; elu is not enclosed by the proof):
#     python -m pimpcs +sweep=tune -m verify.enabled=true \
#       'hydra.sweeper.objectives=[val/success_rate,verify/fraction_of_D]' \
#       'hydra.sweeper.search_space.activation.choices=[sigmoid,tanh]' \
#       hydra.sweeper.study_name=tune-no6-formal
defaults:
  - override /controller: no6
  - override /hydra/sweeper: pimpcs_optuna
  - override /hydra/launcher: joblib

hydra:
  sweeper:
    study_name: tune-no6
    search_space:
      # The acting forms (loss_forms=acting): L2 matched (0 at perfect imitation), L3 ratio
      # (dimensionless, P's scale drops out), L4 barrier (m^2, ~1e-4 where active on the aux
      # set): each weight's gradient share is logged per trial (diag/<term>/grad_share)
      w2: {key: weights.w2, type: float, low: 1.0, high: 1.0e4, log: true}
      w3: {key: weights.w3, type: float, low: 1.0e-3, high: 1.0e4, log: true}
      w4: {key: weights.w4, type: float, low: 1.0e-1, high: 1.0e8, log: true}
      hidden: {key: model.hidden, type: int, low: 6, high: 24}
      depth: {key: model.depth, type: int, low: 1, high: 4}
      activation: {key: model.activation, type: categorical, choices: [sigmoid, tanh, elu]}
      lr: {key: train.lr, type: float, low: 3.0e-4, high: 1.0e-2, log: true}
      epochs: {key: train.epochs, type: int, low: 50, high: 200, step: 25}
      n_aux: {key: aux.n_in, type: int, low: 5000, high: 40000, step: 5000}
  launcher:
    n_jobs: 2
    inner_max_num_threads: 1
  sweep:
    dir: multirun/tune/${hydra.sweeper.study_name}
    subdir: ${hydra.job.num}

train:
  threads: 1

tracking:
  experiment: tune

eval:
  timing_runs: 0     # compute time is not an objective; skip the MPC timing runs
  plots: false
