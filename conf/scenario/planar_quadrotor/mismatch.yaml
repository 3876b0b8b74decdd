# @package scenario.mismatch
# Model mismatch: the plant's mass, inertia and arm length differ from the model the
# controllers (and the MPC) were built for, drawn per episode in the stated ranges.
param_scale:        # plant parameter / nominal, per episode
  m: [0.95, 1.05]
  J: [0.8, 1.2]
  L: [0.9, 1.1]
seed: 104
