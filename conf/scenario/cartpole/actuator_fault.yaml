# @package scenario.actuator_fault
# The motor delivers 15% less force than commanded.
input_loss: 0.15
seed: 206
