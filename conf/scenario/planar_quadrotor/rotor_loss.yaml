# @package scenario.rotor_loss
# One rotor (side drawn per episode) delivers 15% less thrust than commanded.
input_loss: 0.15
seed: 115
