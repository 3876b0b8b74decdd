# @package scenario.wind
# A steady horizontal push on the cart (N).
wind: [0.5]
seed: 202
