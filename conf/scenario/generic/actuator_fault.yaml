# @package scenario.actuator_fault
# Any system: one input (drawn per episode) delivers 10% less than commanded.
input_loss: 0.1
seed: 302
