# @package scenario.light_20
# The vehicle 20% lighter than its model (a payload dropped): the hover thrust 25% too high.
param_scale:
  m: [0.8, 0.8]
seed: 111
