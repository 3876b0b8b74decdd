# @package _global_
# Dose-response of L4 (No. 3) where the state constraint acts during landing: the
# constrained_landing task (D from low, fast-descending starts; test suite low_fast + nominal)
# with the dose_w4 sweep of w4, 10 seeds per weight as one stacked ensemble.
#   python -m pimpcs +experiment=constrained_dose_w4 -m                   (acting forms)
#   python -m pimpcs +experiment=constrained_dose_w4 -m loss_forms=paper  (the paper's forms)
defaults:
  - constrained_landing
  - dose_w4
  - _self_

hydra:
  sweep:
    dir: multirun/constrained_dose_w4/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: constrained-dose-w4
