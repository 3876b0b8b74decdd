# @package _global_
# The cart-pole's surrogate of the offset-free expert that carries its disturbance estimate
# (see offset_free_surrogate.yaml), on the cart-pole's harder suite (test split):
#   python -m pimpcs +experiment=offset_free_surrogate_cartpole
# The bounds: 1.25 x the largest estimates the offset-free expert's observer reports on the
# validation split (python benchmarks/disturbance_range.py --experiment harder_cartpole:
# 0.98 m/s^2 on x', 1.46 rad/s^2 on theta', both under the 1 N push).
defaults:
  - override /dynamics: cartpole
  - override /expert: offset_free
  - override /start_states: random
  - override /scenario: [cartpole/nominal, cartpole/strong_push, cartpole/heavy_pole, cartpole/actuator_fault, cartpole/delay, cartpole/noise]
  - _self_

learner:
  inputs: disturbance
  disturbance_bound: [1.25, 1.85]   # x', theta' (m/s^2, rad/s^2)

start_states:
  n: 600        # random (s0, d) in the start box x the disturbance box

tracking:
  experiment: offset_free_surrogate_cartpole
