# @package _global_
# The cart-pole's harder suite: a 1 N push (a tenth of the force limit), a pole 30% and a cart
# 20% heavier than modelled, a 15% weaker motor, a 50 ms delay, sensor noise.
#   python -m pimpcs.experts +experiment=harder_cartpole
defaults:
  - override /dynamics: cartpole
  - override /scenario: [cartpole/nominal, cartpole/strong_push, cartpole/heavy_pole, cartpole/actuator_fault, cartpole/delay, cartpole/noise]
  - _self_

tracking:
  experiment: harder-cartpole
