# @package scenario.wind
# A steady horizontal push on the cart (N). The MPC and the LQR hold the pole upright 7 cm
# downwind (inside the 10 cm goal); at 0.5 N they settle 11 cm off, outside it.
wind: [0.3]
seed: 202
