# @package _global_
# Table I, controller No. 7: loss set l1_l2_l3aux, auxiliary sampler box.
defaults:
  - /loss_set: l1_l2_l3aux
  - /aux: box
