# @package _global_
# Dose-response of L4 (No. 3: L1 + L2 + L3 + L4): w4 over 8 decades
# (1e-3 .. 1e4; 0 = the term off), 10 seeds per weight as one stacked ensemble, in the
# acting forms and (loss_forms=paper) the paper's. The report plots success and safe rate
# on the test split with 95% CI bands against w4 (dose_response.png on the parent run).
#   python -m pimpcs +experiment=dose_w4 -m                        (acting forms)
#   python -m pimpcs +experiment=dose_w4 -m loss_forms=paper       (the paper's forms)
defaults:
  - ablation_ensemble
  - _self_

hydra:
  sweeper:
    params:
      ensemble_controllers: "[no3]"
      weights.w4: 0,1e-3,1e-2,1e-1,1,10,100,1000,10000
  sweep:
    dir: multirun/dose_w4/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-w4=${weights.w4}

tracking:
  experiment: dose-w4
  tags:
    cell: w4=${weights.w4}
    dose_factor: w4
    dose_weight: ${weights.w4}
