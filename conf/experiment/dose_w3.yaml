# @package _global_
# Dose-response of L3 (No. 5: L1 + L3): w3 over 8 decades, 10 seeds per weight as one stacked
# ensemble (dose/base.yaml: what every dose experiment shares), in the acting forms and
# (loss_forms=paper) the paper's.
#   python -m pimpcs +experiment=dose_w3 -m                        (acting forms)
#   python -m pimpcs +experiment=dose_w3 -m loss_forms=paper       (the paper's forms)
defaults:
  - dose/base
  - _self_

hydra:
  sweeper:
    params:
      ensemble_controllers: "[no5]"
      weights.w3: 0,1e-3,1e-2,1e-1,1,10,100,1000,10000

tracking:
  tags:
    dose_factor: w3
