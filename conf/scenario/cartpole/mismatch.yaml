# @package scenario.mismatch
# The plant's cart mass, pole mass and pole length differ from the model's, per episode.
param_scale:
  M: [0.8, 1.2]
  m: [0.8, 1.2]
  l: [0.9, 1.1]
seed: 204
