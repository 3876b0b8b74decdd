# @package _global_
# Table I as in `ablation`, with each controller's 5 seeds trained as one stacked ensemble:
# 8 jobs (one per controller) instead of 40, each logging its 5 seeds as 5 runs.
#   python -m pimpcs +experiment=ablation_ensemble -m
defaults:
  - ablation

hydra:
  sweeper:
    params:
      seed: "0"

ensemble_seeds: [0, 1, 2, 3, 4]
