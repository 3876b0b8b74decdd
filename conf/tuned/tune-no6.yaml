# @package _global_
# Generated (python -m pimpcs.tune export --study tune-no6), kept as the study's result: trial 0 of the
# Optuna study tune-no6; values [1.0, 1.0]. Run as +tuned=tune-no6 (conf/tuned: exported trials, not
# hand-written experiments).
defaults:
  - override /controller: no6
weights:
  w2: 156.7667719550607
  w3: 141871.01103672135
  w4: 26599.31083868192
model:
  hidden: 16
  depth: 2
  activation: elu
train:
  lr: 0.008803650445861911
  epochs: 100
aux:
  n_in: 35000
