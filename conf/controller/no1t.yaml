# @package _global_
# Control for Table I, "No. 1t": L1 alone with its own learning rate, epochs
# and schedule chosen on the VALIDATION split within Table I's budget (<= 200 epochs at batch
# 1024): the Optuna study sweeps/sweep/tune_l1.yaml (study tune-no1). An L1 that is merely
# under-tuned at the paper's lr and epochs would make any added term look useful; a verdict
# "No. k beats L1" should hold against this row too. Report label: control.
# The values below: study tune-no1 (`python -m pimpcs +sweep=tune_l1 -m hydra.sweeper.n_trials=16
# hydra.sweeper.n_parallel=1 hydra.launcher.n_jobs=1 n_jobs=1 eval.runtime_latency=false`,
# 2026-12-23, 16 trials x seeds 0-2, the acting forms' defaults otherwise), objectives the
# validation split's val/success_rate and val/safe_rate (means over the 10 scenarios); of the
# Pareto trials, the one with the largest sum of the two (a rule picked once the study ended,
# on validation numbers only). Pareto front: trial 0
# (lr 2.29e-3, 150 epochs, constant; val 0.511 / 0.555), trial 5 (2.66e-2, 175, cosine;
# 0.516 / 0.539), trial 13 (3.28e-3, 125, constant; 0.523 / 0.530): trial 0. No test-split
# number was looked at. Re-run the study and copy its chosen trial here to refresh them.
defaults:
  - /loss_set: l1
  - /aux: none

train:
  lr: 0.0022881136684755237
  epochs: 150
  lr_schedule: constant

tracking:
  tags:
    controller: no1t
