# @package _global_
# Data efficiency: Table I's 8 controllers x 10 seeds trained on 3, 5, 10, 20, 50, 100 and all
# 273 of D's trajectories (P fitted on the subset), where imitation alone does not pin the
# control down everywhere. Each training seed draws its own subset (data.subset_seed: null ->
# the run's seed), the same for every controller of that seed: 10 subsets per
# size, and the report's verdicts, paired by seed, count the subsets as random with the seeds
# (the between-seed variance holds the subsets'). The runs carry the tags `cell`
# (n<trajectories>) and `subset_seed`. Seed-dependent data cannot share a stacked ensemble:
# one job per run (7 x 80 = 560; the small sizes train in seconds).
# data.subset_seed=0 restores the former design (one subset per size, the same for all seeds).
#   python -m pimpcs +experiment=data_efficiency -m
#   python -m pimpcs.report --experiment data-efficiency --by cell
defaults:
  - ablation
  - _self_

hydra:
  sweeper:
    params:
      data.trajectories: 3,5,10,20,50,100,273
  sweep:
    dir: multirun/data_efficiency/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-n${data.trajectories}-${hydra.runtime.choices.controller}-seed${seed}

data:
  subset_seed: null   # each seed its own subset of D

tracking:
  experiment: data-efficiency
  tags:
    cell: n${data.trajectories}
