# @package _global_
# Control for Table I, "No. 1w": L1 alone, Jacobian-weighted. Its metric is
# the matched L2's without the model's prediction: ||S^-1 J (h(s) - u_c)||^2, J the input
# Jacobian of one step of the nominal model at the expert's input, S the L2 scaling (exactly
# the matched L2 on a plant linear in the input: tests/test_loss_forms.py). A verdict "L2 helps"
# that No. 1w matches is a better imitation metric, not physics. Report label: control.
defaults:
  - /loss_set: l1
  - /aux: none

loss_forms:
  l1: jacobian

tracking:
  tags:
    controller: no1w   # its own row beside Table I's (the terms alone would read No. 1)
