# @package scenario.light_30
# The vehicle 30% lighter than its model, the inertia alike.
param_scale:
  m: [0.7, 0.7]
  J: [0.7, 0.7]
seed: 113
