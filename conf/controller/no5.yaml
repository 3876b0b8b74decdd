# @package _global_
# Table I, controller No. 5: loss set l1_l3, auxiliary sampler none.
defaults:
  - /loss_set: l1_l3
  - /aux: none
