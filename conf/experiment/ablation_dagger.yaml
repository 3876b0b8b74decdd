# @package _global_
# Table I on DAgger data: each of the 8 controllers x 5 seeds runs its own aggregation
# (conf/data/dagger.yaml: its learner is the run's own loss set, model and seed).
#   python -m pimpcs +experiment=ablation_dagger -m
defaults:
  - ablation
  - override /data: dagger
  - _self_

hydra:
  sweep:
    dir: multirun/ablation_dagger/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: ablation-dagger
