# @package scenario.rotor_loss
# One rotor (side drawn per episode) delivers 15% less thrust than commanded.
low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
input_loss: 0.15
seed: 115
