# The cart-pole's D: a grid over x in [-0.7, 0.7] and theta in [-0.2, 0.2] at rest (the
# system's start box), spacing 0.05 -> 29 x 9 = 261 starts, 78,300 tuples (the quadrotor's D:
# 273 starts, 81,900 tuples).
_target_: pimpcs.expert.data.InitialStateSet
kind: grid
low: null
high: null
spacing: 0.05
