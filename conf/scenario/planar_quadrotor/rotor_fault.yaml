# @package scenario.rotor_fault
# Actuator fault: one rotor (side drawn per episode) delivers 4% less thrust than commanded.
input_loss: 0.04
seed: 106
