# @package scenario.heavy_30
# The vehicle 30% heavier than its model, with the inertia scaled alike (a payload on the
# frame).
param_scale:
  m: [1.3, 1.3]
  J: [1.3, 1.3]
seed: 112
