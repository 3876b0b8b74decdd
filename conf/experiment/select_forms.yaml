# @package _global_
# How the acting forms' settings were chosen: on the validation split only (val/success_rate,
# val/safe_rate: their own episodes, never the test split's), 5 seeds per value as one stacked
# ensemble, the controllers whose terms the setting changes. The runs carry a `cell` tag of
# the setting (report: --by cell).
#   python -m pimpcs +experiment=select_forms -m 'loss_forms.cbf_gamma=0.02,0.05,0.1,0.2'
#   python -m pimpcs +experiment=select_forms -m 'ensemble_controllers=[no5,no8]' \
#       'lyapunov.decrease=0,0.02,0.05,0.1'
defaults:
  - ablation_ensemble
  - _self_

hydra:
  sweeper:
    params:
      ensemble_controllers: "[no3,no6]"
  sweep:
    dir: multirun/select_forms/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-ensemble

ensemble_seeds: [0, 1, 2, 3, 4]

tracking:
  experiment: select-forms
  tags:
    cell: gamma=${loss_forms.cbf_gamma},decrease=${lyapunov.decrease}
