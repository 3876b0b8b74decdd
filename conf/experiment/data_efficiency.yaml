# @package _global_
# Data efficiency: Table I's 8 controllers x 10 seeds trained on 3, 5, 10, 20, 50, 100 and all
# 273 of D's trajectories (a seeded subset, the same for every controller: data.subset_seed; P
# fitted on the subset), where imitation alone does not pin the control down everywhere.
# One report per size: the runs carry the tag `cell` (n<trajectories>).
#   python -m pimpcs +experiment=data_efficiency -m
#   python -m pimpcs.report --experiment data-efficiency --by cell
defaults:
  - ablation_ensemble
  - _self_

hydra:
  sweeper:
    params:
      data.trajectories: 3,5,10,20,50,100,273
  sweep:
    dir: multirun/data_efficiency/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-n${data.trajectories}-ensemble

tracking:
  experiment: data-efficiency
  tags:
    cell: n${data.trajectories}
