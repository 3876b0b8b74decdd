# @package _global_
# Table I, controller No. 8: loss set l1_l3aux, auxiliary sampler box.
defaults:
  - /loss_set: l1_l3aux
  - /aux: box
