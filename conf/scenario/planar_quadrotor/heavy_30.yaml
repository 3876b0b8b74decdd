# @package scenario.heavy_30
# The vehicle 30% heavier than its model, with the inertia scaled alike (a payload on the
# frame).
low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
param_scale:
  m: [1.3, 1.3]
  J: [1.3, 1.3]
seed: 112
