# @package scenario.heavy_20
# A payload: the vehicle is 20% heavier than the model every controller was built for (the
# hover thrust is 20% short; 1.22 of the 4x thrust margin). The harder suite
# (+experiment=harder): magnitudes a real vehicle meets.
param_scale:
  m: [1.2, 1.2]
seed: 110
