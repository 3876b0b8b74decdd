# @package _global_
# Control for Table I (issue 41, item 4), "No. 1t": L1 alone with its own learning rate, epochs
# and schedule chosen on the VALIDATION split within Table I's budget (<= 200 epochs at batch
# 1024): the Optuna study sweeps/sweep/tune_l1.yaml (study tune-no1). An L1 that is merely
# under-tuned at the paper's lr and epochs would make any added term look useful; a verdict
# "No. k beats L1" should hold against this row too. Report label: control.
# The values below: see docs/losses.md ("The controls"), which names the study run that chose
# them and its date; re-run the study and copy its Pareto trial here to refresh them.
defaults:
  - /loss_set: l1
  - /aux: none

train:
  lr: 1.0e-3
  epochs: 200
  lr_schedule: constant

tracking:
  tags:
    controller: no1t
