# @package _global_
# Table I in the paper's regime (expert=paper: no y >= 0 constraint, aggressive landing, a
# fifth of the successors in D below the ground), with and without filtering them
# (data.filter, pimpcs/feasibility.py). The suite is the nominal task and the OOD starts: the
# paper's own evaluation, against the paper-regime expert as the MPC baseline.
#   python -m pimpcs +experiment=ablation_paper -m data.filter=none      (one sweep, one report
#   python -m pimpcs +experiment=ablation_paper -m data.filter=resolve    per filter)
defaults:
  - ablation
  - override /expert: paper
  - override /scenario: [planar_quadrotor/nominal, planar_quadrotor/ood]
  - _self_

hydra:
  sweep:
    dir: multirun/ablation_paper/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${hydra.runtime.choices.controller}-${data.filter}-seed${seed}

tracking:
  experiment: ablation-paper
