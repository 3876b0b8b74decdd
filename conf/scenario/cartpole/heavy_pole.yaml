# @package scenario.heavy_pole
# The pole 30% heavier and the cart 20% heavier than the model's.
param_scale:
  M: [1.2, 1.2]
  m: [1.3, 1.3]
seed: 211
