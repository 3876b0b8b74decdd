# @package scenario.ood
# Out of distribution as the paper defines it: starts outside the convex hull of the states of
# D (checked by LP), drawn from a wider, higher box with tilt, velocities and spin.
low: [-4.0, 2.5, -0.3, -1.0, -1.0, -0.5]
high: [4.0, 9.0, 0.3, 1.0, 1.0, 0.5]
outside_hull: true
seed: 101
