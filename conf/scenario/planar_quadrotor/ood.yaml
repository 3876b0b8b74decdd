# @package scenario.ood
# Out of distribution as the paper defines it: starts outside the convex hull of the states of
# D (checked by LP), drawn from a wider, higher box with tilt, velocities and spin (the
# system's ood_box).
outside_hull: true
seed: 101
