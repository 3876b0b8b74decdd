# @package _global_
# Table I, controller No. 4: loss set l1_l2_l3, auxiliary sampler none.
defaults:
  - override /loss_set: l1_l2_l3
  - override /aux: none
