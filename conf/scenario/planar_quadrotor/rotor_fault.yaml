# @package scenario.rotor_fault
# Actuator fault: one rotor (side drawn per episode) delivers 4% less thrust than commanded.
low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
input_loss: 0.04
seed: 106
