# @package _global_
# Table I with the paper's printed forms of L2-L4 (loss_forms=paper: Euler successor, L2 against
# D's successors, L3 without margin, L4 on g(s^+)), 8 controllers x 10 seeds as two stacked
# ensembles. Beside +experiment=ablation (the acting forms) it shows what the forms
# change: with these, L4 on y >= 0 has exactly zero gradient (docs: losses).
#   python -m pimpcs +experiment=ablation_paper_forms -m
defaults:
  - ablation_ensemble
  - override /loss_forms: paper
  - _self_

hydra:
  sweep:
    dir: multirun/ablation_paper_forms/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: ablation-paper-forms
