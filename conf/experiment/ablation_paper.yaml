# @package _global_
# Table I in the paper's regime (expert=paper: no y >= 0 constraint, aggressive landing, a
# fifth of the successors in D below the ground), with and without filtering them
# (data.filter, pimpcs/feasibility.py). The suite is the nominal task and the OOD starts: the
# paper's own evaluation, against the paper-regime expert as the MPC baseline. All 8
# controllers x 10 seeds as two stacked ensembles per filter (4 jobs); one report per filter
# (the runs carry the tag `cell`: filter=<none|resolve>).
#   python -m pimpcs +experiment=ablation_paper -m
#   python -m pimpcs +experiment=ablation_paper -m data.filter=resolve        (one filter)
#   python -m pimpcs.report --experiment ablation-paper --by cell
defaults:
  - ablation_ensemble
  - override /expert: paper
  - override /scenario: [planar_quadrotor/nominal, planar_quadrotor/ood]
  - _self_

hydra:
  sweeper:
    params:
      data.filter: none,resolve
  sweep:
    dir: multirun/ablation_paper/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${data.filter}-ensemble

tracking:
  experiment: ablation-paper
  tags:
    cell: filter=${data.filter}
