# @package _global_
# Table I on DAgger data: the 8 controllers x 5 seeds trained on the same aggregated D per
# seed, the one +experiment=robust builds (data=dagger, learner No. 8; its rounds are cached,
# so after the robust study this costs training only). Same data for every controller: the
# comparison isolates the loss terms. One job per run: D depends on the seed, so the sweeper
# makes no ensembles of these runs.
#   python -m pimpcs +experiment=ablation_dagger -m
defaults:
  - ablation
  - override /data: dagger
  - _self_

data:
  learner: 8

hydra:
  sweep:
    dir: multirun/ablation_dagger/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: ablation-dagger
