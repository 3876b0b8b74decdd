# @package _global_
# Table I, controller No. 1: loss set l1, auxiliary sampler none.
defaults:
  - /loss_set: l1
  - /aux: none
