# The cart-pole's D: a grid over x in [-0.8, 0.8] and theta in [-0.3, 0.3] at rest, spacing 0.1
# -> 17 x 7 = 119 starts (the system's start box).
_target_: pimpcs.expert.data.InitialStateSet
kind: grid
low: null
high: null
spacing: 0.1
