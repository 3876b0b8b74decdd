# @package _global_
# Table I, controller No. 6: loss set l1_l2_l3aux_l4aux, auxiliary sampler box.
defaults:
  - /loss_set: l1_l2_l3aux_l4aux
  - /aux: box
