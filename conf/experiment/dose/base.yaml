# @package _global_
# What every dose-response experiment shares (dose_w2, dose_w3, dose_w4 name the weight in
# tracking.tags.dose_factor, its controller and its levels): one loss weight over 8 decades
# (1e-3 .. 1e4; 0 = the term off), 10 seeds per weight as one stacked ensemble. The report
# plots success and safe rate on the test split with 95% CI bands against the weight
# (dose_response.png on the parent run).
defaults:
  - /experiment/ablation_ensemble
  - _self_

hydra:
  sweep:
    dir: multirun/dose_${tracking.tags.dose_factor}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${tracking.tags.cell}

tracking:
  experiment: dose-${tracking.tags.dose_factor}
  tags:
    dose_factor: ???  # w2 | w3 | w4: the weight the experiment varies
    dose_weight: ${weights.${tracking.tags.dose_factor}}
    cell: ${tracking.tags.dose_factor}=${tracking.tags.dose_weight}
