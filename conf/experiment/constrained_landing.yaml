# @package _global_
# A task where the state constraint acts during landing: D from 273 random starts low and
# descending fast (the low_fast box: y 1-2 m, ydot -5.5..-4 m/s, drifting sideways), where the
# expert brakes against y >= 0 (tightened by expert.constraint_margin), and a test suite of
# such starts. Here L4 (in a form with a gradient) has rows to act on, which the paper's grid
# starts 3.5-6.5 m up never give it. 8 controllers x 10 seeds as two stacked ensembles.
#   python -m pimpcs +experiment=constrained_landing -m
defaults:
  - ablation_ensemble
  - override /start_states: random
  - override /scenario: [planar_quadrotor/low_fast, planar_quadrotor/nominal]
  - _self_

start_states:
  low: [-1.0, 1.0, -0.1, -3.0, -5.5, -0.5]
  high: [1.0, 2.0, 0.1, 3.0, -4.0, 0.5]
  n: 273
  seed: 0

hydra:
  sweep:
    dir: multirun/constrained_landing/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: constrained-landing
