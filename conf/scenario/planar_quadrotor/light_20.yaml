# @package scenario.light_20
# The vehicle 20% lighter than its model (a payload dropped): the hover thrust 25% too high.
low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
param_scale:
  m: [0.8, 0.8]
seed: 111
