# @package _global_
# The tuned-L1 control (conf/controller/no1t.yaml): No. 1 (L1 alone) given its
# own learning rate and epochs, chosen on the VALIDATION split (val/success_rate, val/safe_rate,
# the means over the scenarios; never the test split), within Table I's budget: at most its 200
# epochs at batch 1024, so never more gradient steps than the rows it is compared with.
#   python -m pimpcs +sweep=tune_l1 -m [hydra.sweeper.n_trials=20]
#   python -m pimpcs.tune show --study tune-no1     (then copy lr and epochs into no1t.yaml)
defaults:
  - override /controller: no1
  - override /hydra/sweeper: pimpcs_optuna
  - override /hydra/launcher: joblib

hydra:
  sweeper:
    study_name: tune-no1
    n_trials: 20
    search_space:
      lr: {key: train.lr, type: float, low: 1.0e-4, high: 3.0e-2, log: true}
      epochs: {key: train.epochs, type: int, low: 25, high: 200, step: 25}
      schedule: {key: train.lr_schedule, type: categorical, choices: [constant, cosine]}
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
  timing_runs: 0
  plots: false
