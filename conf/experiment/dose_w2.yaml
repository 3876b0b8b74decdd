# @package _global_
# Dose-response of L2 (No. 2: L1 + L2): w2 over 8 decades
# (1e-3 .. 1e4; 0 = the term off), 10 seeds per weight as one stacked ensemble, in the
# acting forms and (loss_forms=paper) the paper's. The report plots success and safe rate
# on the test split with 95% CI bands against w2 (dose_response.png on the parent run).
#   python -m pimpcs +experiment=dose_w2 -m                        (acting forms)
#   python -m pimpcs +experiment=dose_w2 -m loss_forms=paper       (the paper's forms)
defaults:
  - ablation_ensemble
  - _self_

hydra:
  sweeper:
    params:
      ensemble_controllers: "[no2]"
      weights.w2: 0,1e-3,1e-2,1e-1,1,10,100,1000,10000
  sweep:
    dir: multirun/dose_w2/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-w2=${weights.w2}

tracking:
  experiment: dose-w2
  tags:
    cell: w2=${weights.w2}
    dose_factor: w2
    dose_weight: ${weights.w2}
