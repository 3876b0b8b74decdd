# @package scenario.strong_push
# A steady horizontal push of 1 N on the cart (a tenth of the force limit): without integral
# action a controller holds the pole upright the push's steady-state offset off centre.
# The harder suite (+experiment=harder_cartpole).
wind: [1.0]
seed: 210
