# @package _global_
# Table I, controller No. 2: loss set l1_l2, auxiliary sampler none.
defaults:
  - /loss_set: l1_l2
  - /aux: none
