# @package _global_
# Table I, controller No. 3: loss set l1_l2_l3_l4, auxiliary sampler none.
defaults:
  - /loss_set: l1_l2_l3_l4
  - /aux: none
