# @package _global_
# Dose-response of L3 (No. 5: L1 + L3): w3 over 8 decades
# (1e-3 .. 1e4; 0 = the term off), 10 seeds per weight as one stacked ensemble, in the
# acting forms and (loss_forms=paper) the paper's. The report plots success and safe rate
# on the test split with 95% CI bands against w3 (dose_response.png on the parent run).
#   python -m pimpcs +experiment=dose_w3 -m                        (acting forms)
#   python -m pimpcs +experiment=dose_w3 -m loss_forms=paper       (the paper's forms)
defaults:
  - ablation_ensemble
  - _self_

hydra:
  sweeper:
    params:
      ensemble_controllers: "[no5]"
      weights.w3: 0,1e-3,1e-2,1e-1,1,10,100,1000,10000
  sweep:
    dir: multirun/dose_w3/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-w3=${weights.w3}

tracking:
  experiment: dose-w3
  tags:
    cell: w3=${weights.w3}
    dose_factor: w3
    dose_weight: ${weights.w3}
