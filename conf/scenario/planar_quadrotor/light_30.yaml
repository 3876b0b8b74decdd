# @package scenario.light_30
# The vehicle 30% lighter than its model, the inertia alike.
low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
param_scale:
  m: [0.7, 0.7]
  J: [0.7, 0.7]
seed: 113
