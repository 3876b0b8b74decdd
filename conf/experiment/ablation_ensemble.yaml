# @package _global_
# Table I as two stacked ensembles named here: the 2 jobs that `+experiment=ablation -m` makes
# itself, No. 1-5 x 10 seeds (50 members, no auxiliary states) and No. 6-8 x 10 seeds (30 members
# with the auxiliary set: ~1.6x the cost per member), each logging its runs. The base of the
# experiments that name their ensembles (ensemble_controllers: the dose sweeps, select_forms, ...);
# choose runs here with 'ensemble_controllers=[no3,no4]' / 'ensemble_seeds=[0,1]', not controller=
# or seed= (which the lists replace). Every run equals the separate job of its controller and
# seed up to float rounding (tests/test_ensemble).
#   python -m pimpcs +experiment=ablation_ensemble -m
defaults:
  - ablation

hydra:
  sweeper:
    params:
      controller: no1   # a placeholder: each member is composed as controller=<its name>
      seed: "0"
      ensemble_controllers: "[no1,no2,no3,no4,no5],[no6,no7,no8]"
  sweep:
    subdir: ${hydra.job.num}-ensemble

ensemble_seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
